"""Measuring the bench itself (``hil bench``): lockstep speed, where a tick's time goes, a tick's
cost, the host's own timing floor."""
