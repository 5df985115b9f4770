"""Running a scenario: the configuration and its checks, the runner, the nodes' bodies and their
timing drivers, the child processes, the results of a run (``hil run``, ``hil ecu``)."""
