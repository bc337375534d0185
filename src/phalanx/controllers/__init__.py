"""Controllers behind one interface (:class:`Controller`): ``init`` and ``step``."""

from phalanx.controllers.base import Controller, Signals
from phalanx.controllers.feedback_linearization import (
    ErrorState,
    FeedbackLinearization,
    formation_error,
)

__all__ = ["Controller", "ErrorState", "FeedbackLinearization", "Signals", "formation_error"]
