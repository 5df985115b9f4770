"""Bus logs: tools for candump logs (``hil log``) and the log-replay regression (``hil replay``)."""
