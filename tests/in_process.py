"""Run one of the project's command lines inside the test process, as `python SCRIPT ARGS`
would run it, for the many cases where a process of its own is not the point (a bad flag, a
refused folder, a damaged file): it saves the interpreter's start and the imports, about 0.7 s
of CPU a run.

`run_here(script, *args, cwd=...)` runs the statements of the script's own
`if __name__ == "__main__":` block (compiled from the file, so it is always the real entry point
and its error handling), with the sys.argv and working folder of `python SCRIPT ARGS`,
fds 1 and 2 (and sys.stdout, sys.stderr on them) captured as a child's pipes are, and Python's
default warning filters (a warning shows on the run's stderr, not in pytest's summary); sys.argv, the
folder, the fds, the umask and the signal handlers are put back afterwards. It returns what
`subprocess.run(..., capture_output=True, text=True)` returns, the exit code decoded from
SystemExit as the interpreter does (an uncaught exception: its traceback on stderr, exit 1). It
is bounded like a subprocess: a run longer than `timeout` is interrupted (SIGALRM) and raises
subprocess.TimeoutExpired. A run that starts a process of its own (a worker pool) fails: keep
those in a subprocess.

What needs a process of its own stays one: signals, killed workers or parents, an output
encoding, a stand-in pymunk on the path, checks made at import time.
"""

import ast
import contextlib
import functools
import importlib
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import traceback
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGALRM)


SCRIPTS = ("ailrs.py", "expert.py", "highway.py")   # the project's command lines


@functools.cache
def entry_point(script):
    """The call `script`'s `if __name__ == "__main__":` block makes, as a function of its
    module: the block's own statements, compiled from the file and run in the module's
    namespace (whatever the block says, the run here is the real entry point)."""
    assert script in SCRIPTS, f"{script} is not one of the project's command lines"
    path = ROOT / script
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    blocks = [node for node in tree.body if isinstance(node, ast.If)
              and ast.unparse(node.test) == "__name__ == '__main__'"]
    assert len(blocks) == 1 and not blocks[0].orelse, \
        f"{script}: no single `if __name__ == '__main__':` block"
    body = compile(ast.Module(body=blocks[0].body, type_ignores=[]), str(path), "exec")

    def call(module):
        exec(body, vars(module))   # ends in `raise SystemExit(...)`, or returns (exit 0)
    return call


class _Hung(BaseException):
    """Raised by SIGALRM in a run past its timeout (a BaseException: no `except Exception` of
    the code under test may swallow it)."""


def _exit_code(code, stderr):
    """The exit status of `raise SystemExit(code)`, as the interpreter makes it."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    print(code, file=stderr)
    return 1


def _show_on_stderr(message, category, filename, lineno, file=None, line=None):
    sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


@contextlib.contextmanager
def _fresh_process_state(argv, cwd):
    """sys.argv, the working folder, the umask, the signal handlers and the warning filters of
    a fresh `python SCRIPT` for the duration of the block."""
    saved_argv, saved_cwd = sys.argv, os.getcwd()
    umask = os.umask(0o022)
    os.umask(umask)
    handlers = {signum: signal.getsignal(signum) for signum in SIGNALS}
    try:
        sys.argv = list(argv)
        os.chdir(cwd)
        with warnings.catch_warnings():
            # Python's filters when started without -W (pytest's are for its own tests): a
            # warning the run emits goes to its stderr, as it would from a subprocess.
            warnings.resetwarnings()
            for category in (ResourceWarning, ImportWarning, PendingDeprecationWarning,
                             DeprecationWarning):
                warnings.simplefilter("ignore", category)
            warnings.filterwarnings("default", category=DeprecationWarning,
                                    module=Path(argv[0]).stem)     # the script, as __main__
            warnings.showwarning = _show_on_stderr
            yield
    finally:
        sys.argv = saved_argv
        os.chdir(saved_cwd)
        os.umask(umask)
        for signum, handler in handlers.items():
            signal.signal(signum, handler)


@contextlib.contextmanager
def _captured_fds(outcome):
    """fds 1 and 2 (and sys.stdout, sys.stderr on them) into files; their text goes to
    outcome["stdout"] and outcome["stderr"] at the end."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved_streams = sys.stdout, sys.stderr
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        saved_fds = os.dup(1), os.dup(2)
        try:
            os.dup2(out.fileno(), 1)
            os.dup2(err.fileno(), 2)
            sys.stdout = open(1, "w", encoding="utf-8", closefd=False)
            sys.stderr = open(2, "w", encoding="utf-8", errors="backslashreplace", closefd=False,
                              buffering=1)
            yield
        finally:
            for stream in (sys.stdout, sys.stderr):
                stream.flush()
            sys.stdout, sys.stderr = saved_streams
            for fd, saved in zip((1, 2), saved_fds):
                os.dup2(saved, fd)
                os.close(saved)
            for name, file in (("stdout", out), ("stderr", err)):
                file.seek(0)
                outcome[name] = file.read().decode("utf-8", "replace")


def run_here(script, *args, cwd=ROOT, timeout=120):
    """`python ROOT/script args` in this process (see the module's docstring): a
    subprocess.CompletedProcess with returncode, stdout and stderr."""
    before = set(multiprocessing.active_children())
    module = importlib.import_module(Path(script).stem)
    argv = [str(ROOT / script), *map(str, args)]
    outcome = {}

    def hung(signum, frame):
        raise _Hung

    try:
        with _fresh_process_state(argv, cwd), _captured_fds(outcome):
            signal.signal(signal.SIGALRM, hung)
            signal.setitimer(signal.ITIMER_REAL, timeout)
            try:
                code = _exit_code(entry_point(script)(module), sys.stderr)   # its return value
            except SystemExit as stop:
                code = _exit_code(stop.code, sys.stderr)
            except Exception:             # what the interpreter prints, and its exit status
                traceback.print_exc()
                code = 1
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
    except _Hung:
        raise subprocess.TimeoutExpired(argv, timeout, outcome.get("stdout"),
                                        outcome.get("stderr")) from None
    started = set(multiprocessing.active_children()) - before
    assert not started, f"{script} {args} started {started}: run it in a subprocess"
    return subprocess.CompletedProcess([sys.executable, *argv], code, outcome["stdout"],
                                       outcome["stderr"])
