"""What is computed from a finished run: ``metrics`` (shape error, settling, effort, ...)
and ``hinf`` (the H-infinity criterion, eq. (46))."""
