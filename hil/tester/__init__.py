"""The bench as a diagnostic tester: the UDS client (``hil diag``), the programming sequence
(``hil flash``), calibration images (``hil image``) and the flash tool inside a lockstep run."""
