"""The one error type that reaches the user as a single line (exit status 2)."""


class InputError(Exception):
    """Bad user input: `key` names the offending scene key or file, `message` says what is wrong."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


class SolverError(RuntimeError):
    """The linear solver failed (singular factorisation, no convergence): one line, exit 1."""
