"""The root of the agent's errors: every error the agent raises on purpose is an :class:`AgentError`.

Each also subclasses the builtin it always was (``ValueError`` for bad input or configuration,
``RuntimeError`` for a failure while running), so code that catches those still catches it.
``uwb-swarm`` turns an :class:`AgentError` into one line on stderr and exit code 2
(:func:`agent.cli.exit_code`).
"""


class AgentError(Exception):
    """A robot's agent, its sources, outputs, configuration or command line cannot do what was asked."""
