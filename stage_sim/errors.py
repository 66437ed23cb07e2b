"""User-facing errors: every message names the file, the key, the bad value and what is allowed."""


class ModelError(ValueError):
    """Bad user input (a model file, a scenario setting or a CLI option).

    The CLI prints the message without a traceback and exits with status 2.
    """

    def __init__(self, file, key, value, allowed):
        self.file, self.key, self.value, self.allowed = str(file), key, value, allowed
        super().__init__(f"{self.file}: key '{key}' = {value!r}: {allowed}")


class SimulationError(RuntimeError):
    """A simulation diverged or left its valid range; the message says which channel and when."""


def exit_status(fn, *args, prog: str = "stage-sim") -> int:
    """Run fn(*args): 0; for bad input and unstable runs one line on stderr and exit status 2; on
    Ctrl-C or SIGTERM a line and 130 (outputs are written as complete sets, so nothing partial remains)."""
    import signal
    import sys

    def terminate(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        fn(*args)
    except (ModelError, SimulationError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; results of the unfinished step were not written", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0
