"""Controllers behind one interface (:class:`Controller`): ``init`` and ``step``."""

from .base import Controller, Signals
from .feedback_linearization import ErrorState, FeedbackLinearization, formation_error

__all__ = ["Controller", "ErrorState", "FeedbackLinearization", "Signals", "formation_error"]
