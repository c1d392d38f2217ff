"""The errors that reach the user as a single line: bad input (exit status 2), a failed solver (1),
a stop by signal (128 + signal), a blow-up of the cell dynamics (3)."""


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


class BlowUp(RuntimeError):
    """The cell dynamics produced a value that is not finite: the run stops, exit status 3.

    Raised before the value is taken into the state, so nothing non-finite reaches run.h5;
    the run file keeps its last checkpoint (t_checkpoint, set by the loop).
    """

    status = 3

    def __init__(self, t: float, what: str):
        self.t, self.what = float(t), what
        self.run_file, self.t_checkpoint = "", None
        super().__init__(f"blow-up in the step from t = {self.t:g}: {what}")
