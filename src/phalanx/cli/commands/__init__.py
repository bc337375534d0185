"""Further CLI commands, one module each with a ``register(app)`` function.

Modules here import heavy dependencies inside their command functions, so that
``phalanx --help`` stays fast.
"""
