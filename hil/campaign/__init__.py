"""HIL test campaigns (issue 12): scenario suites with verdicts and reports."""
