"""The one error type that reaches the user as a single line (exit status 2)."""


class InputError(Exception):
    """Bad user input: `key` names the offending scene key or file, `message` says what is wrong."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


class SolverError(RuntimeError):
    """The linear solver failed (singular factorisation, no convergence): one line, exit 1."""


class Interrupted(Exception):
    """A run stopped by SIGINT/SIGTERM after a whole step, with a checkpoint at time `t` written."""

    def __init__(self, signum: int, t: float, run_file: str):
        import signal

        self.signum, self.t, self.run_file = int(signum), float(t), str(run_file)
        self.signame = signal.Signals(self.signum).name
        super().__init__(f"stopped by {self.signame} at t = {self.t:g}")

    @property
    def status(self) -> int:
        """Return the shell's status for a process ended by this signal (128 + signal number)."""
        return 128 + self.signum
