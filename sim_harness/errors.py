"""The root of the test harness's errors: every error the harness raises on purpose is a
:class:`HarnessError` (the ``uwb-swarm`` harness commands turn it into one line and exit code 2)."""


class HarnessError(Exception):
    """A simulation, scoring, report, experiment or benchmark that cannot be run as asked."""
