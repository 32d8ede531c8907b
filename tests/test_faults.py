"""The guarantees of README's "Threat model", each tested by its outcome through the command
line: `python ailrs.py ...` with tiny settings, its exit code, its one line on stderr and what
is then on disk. None of these tests knows how a guarantee is made. What is about a process
(signals, kills, workers, start methods, memory limits, an output encoding) runs in a process of
its own; a refusal or a run's files run the same entry point in this process (run_here).

The crash test proves the checkpoint as SQLite proves its journal: a short run is killed
(os._exit, no cleanup) at each write in turn, and every one of those runs, resumed, ends bit
for bit where the run that was never killed ends.

Exit codes: 0 done, 1 the file system or training failed, 2 a bad argument or file, 130 Ctrl-C,
143 SIGTERM.
"""

import os
import shlex
import shutil
import signal
import stat
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from in_process import run_here

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--n-directions", "2", "--top-k", "2", "--n-rays", "4", "--vehicles", "2",
        "--episode-seconds", "2", "--demo-episodes", "1", "--eval-episodes", "1",
        "--curve-episodes", "1", "--bc-steps", "10"]
ITERS = 2                                 # the reference run's length

# `python driver.py MODE K LOG ARGS...` is `python ailrs.py ARGS...` with the project's one
# write helper, expert.write_atomic, wrapped from outside (no hook in the code under test):
# each call appends its file's name to LOG, and MODE acts at the K-th call. MODE "each" runs
# the "MODE K LOG ARGS..." lines of the file K, each in a fork of this process (imports done,
# the start of a `python ailrs.py` saved), its stderr in LOG.err, and prints their exit codes.
DRIVER = r"""
import multiprocessing, os, resource, runpy, shlex, signal, sys
import numpy as np
sys.path.insert(0, ROOT)
import expert, highway

mode, k, log, *args = sys.argv[1:]
calls, write_atomic = [], expert.write_atomic


def wrapped(path, write, **kwargs):
    name = os.path.basename(path)
    if mode == "crash" and k == 0:
        os._exit(99)                              # killed before the run's first write
    calls.append(name)
    with open(log, "a") as f:
        f.write(name + "\n")
    if mode == "tear" and len(calls) == k:        # killed inside the k-th write: its temporary
        def write_then_die(f):                    # file is filled, not yet in place
            write(f)
            f.flush()
            os._exit(99)
        return write_atomic(path, write_then_die, **kwargs)
    result = write_atomic(path, write, **kwargs)
    if mode == "crash" and len(calls) == k:       # killed right after the k-th write
        os._exit(99)
    if mode == "mark" and calls.count("state.npz") == k:
        open(log + ".mark", "w").close()          # the k-th checkpoint is on disk
    return result


expert.write_atomic = wrapped
in_iteration_1 = []                               # set once progress.csv was first written


def stepping(step):
    def wrapped_step(*a, **kw):
        worker = multiprocessing.parent_process() is not None
        if (worker or "progress.csv" in calls) and not in_iteration_1:
            in_iteration_1.append(1)              # the first step of iteration 1's rollouts
            if mode == "sigint":
                os.kill(os.getpid(), signal.SIGINT)
            if mode == "sigint-in-a-finalizer":   # the Ctrl-C lands while an object is freed
                Dying()
            if mode == "oom":                     # 2 GiB, beyond the limit set below
                np.empty(2**28)
        return step(*a, **kw)
    return wrapped_step


class Dying:
    def __del__(self):
        os.kill(os.getpid(), signal.SIGINT)
        sum(range(100))                           # its handler runs here


for cls in (highway.Highway, highway.HighwayBatch):
    cls.step = stepping(cls.step)


def run(args):
    if mode == "oom":                             # 512 MiB more than this process has now
        with open("/proc/self/status") as f:
            size = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize"))
        resource.setrlimit(resource.RLIMIT_AS, (size + 2**29, resource.RLIM_INFINITY))
    if mode == "start":
        multiprocessing.set_start_method(["fork", "forkserver", "spawn"][int(k)])
    sys.argv = ["ailrs.py", *args]                # run from ROOT, as a user types it
    runpy.run_path("ailrs.py", run_name="__main__")


if mode != "each":
    k = int(k)
    run(args)
else:
    for line in open(k).read().splitlines():
        pid = os.fork()
        if pid == 0:
            mode, k, log, *args = shlex.split(line)
            k = int(k)
            os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
            os.dup2(os.open(log + ".err", os.O_WRONLY | os.O_CREAT | os.O_TRUNC), 2)
            try:
                run(args)
            except SystemExit as stop:
                os._exit(stop.code if isinstance(stop.code, int) else 1)
            os._exit(0)
        print(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]), flush=True)
"""
METHODS = ["fork", "forkserver", "spawn"]


def ailrs(*args, env=None, timeout=60):
    """`python ailrs.py ARGS` run from the repository's folder."""
    return subprocess.run([sys.executable, "ailrs.py", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout, errors="replace")


def here(*args, timeout=60):
    """`python ailrs.py ARGS` run in this process (in_process.run_here): for what needs no
    process of its own, a refusal, a run's files."""
    return run_here("ailrs.py", *map(str, args), timeout=timeout)


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    path = tmp_path_factory.mktemp("driver") / "driver.py"
    path.write_text(f"ROOT = {str(ROOT)!r}\n" + DRIVER)

    def command(mode, k, log, *args):
        return [sys.executable, str(path), mode, str(k), str(log), *map(str, args)]
    return command


def drive(command, timeout=60):
    return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def one_line(r, code, *words):
    """r failed with exit `code` and one line on stderr holding each of `words`."""
    assert r.returncode == code, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    for word in words:
        assert str(word) in lines[0], (word, lines[0])
    return lines[0]


def entries(folder):
    """Everything under `folder` (links and fifos as what they are, never followed)."""
    found = {}
    for path in sorted(Path(folder).rglob("*")):
        mode = path.lstat().st_mode
        found[str(path.relative_to(folder))] = (
            ("link", os.readlink(path)) if path.is_symlink() else ("fifo",) if
            stat.S_ISFIFO(mode) else ("folder",) if path.is_dir() else path.read_bytes())
    return found


def learned(folder):
    """theta, the running statistic (whence mu, Sigma), the discriminator and the generator's
    state in a run's state.npz: what a run computes, which its every replay must give bit for
    bit."""
    with np.load(Path(folder) / "state.npz", allow_pickle=False) as f:
        arrays = {key: f[key] for key in f.files if "rng" in key or f[key].dtype.kind in "fi"
                  and any(word in key.lower() for word in ("theta", "mean", "m2", "count",
                                                           "mu", "sigma", "weights", "bias"))}
    assert "theta" in arrays and len(arrays) >= 3, sorted(arrays)
    return arrays


def assert_same_run(folder, reference):
    got, want = learned(folder), learned(reference)
    assert got.keys() == want.keys()
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key, strict=True)


def iteration(folder):
    with np.load(Path(folder) / "state.npz", allow_pickle=False) as f:
        return int(f["iteration"])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A finished run of ITERS iterations, never interrupted; tests copy it to change it."""
    folder = tmp_path_factory.mktemp("reference") / "run"
    r = ailrs("--iters", ITERS, "--workers", 1, "--out", folder, *TINY)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    return folder


@pytest.fixture
def run_copy(reference, tmp_path):
    shutil.copytree(reference, tmp_path / "run", symlinks=True)
    return tmp_path / "run"


def resume_command(output):
    """The `python ailrs.py --resume DIR` (or --eval) a stopped run printed, as an argv."""
    lines = [line for line in output.splitlines() if "python " in line and "ailrs.py --" in line]
    assert lines, output
    return [sys.executable] + shlex.split(lines[-1].rsplit("python ", 1)[1])


# ------------------------------------------------------------------ the checkpoint, crashed
def test_a_run_killed_after_any_write_resumes_to_the_same_numbers(driver, reference, tmp_path):
    # Killed (no cleanup) right after its k-th write for every k, or inside a checkpoint's
    # write (its temporary file filled, not yet in place): `--resume DIR` ends bit for bit as
    # the run never killed. Killed before the first checkpoint exists (state.npz is the first
    # write), there is nothing to resume: --resume refuses in one line and changes nothing;
    # `--out DIR` takes the folder again if it is empty, else (a temporary file left) refuses.
    log, whole = tmp_path / "writes", tmp_path / "whole"
    r = drive(driver("count", 0, log, "--iters", ITERS, "--workers", 1, "--out", whole, *TINY))
    assert r.returncode == 0, r.stderr
    writes = log.read_text().split()
    assert writes[0] == "state.npz" and writes.count("state.npz") == ITERS + 1, writes
    assert_same_run(whole, reference)          # the wrapping changes nothing
    states = [k for k, name in enumerate(writes, 1) if name == "state.npz"]
    cases = [("crash", k) for k in range(len(writes) + 1)] + \
            [("tear", k) for k in (states[0], states[-1])]
    empty = [("crash", 0), ("tear", states[0])]               # no checkpoint yet
    codes = forked(driver, tmp_path, [
        [mode, k, tmp_path / f"log-{mode}-{k}", "--iters", ITERS, "--workers", 1,
         "--out", tmp_path / f"{mode}-{k}", *TINY] for mode, k in cases])
    assert codes == [99] * len(cases), (codes, [
        (tmp_path / f"log-{mode}-{k}.err").read_text()[-1000:] for mode, k in cases])

    before = {case: entries(tmp_path / "{}-{}".format(*case)) for case in empty}
    resumable = [case for case in cases if case not in empty]
    codes = forked(driver, tmp_path, [["count", 0, tmp_path / "resume-{}-{}".format(*case),
                                       "--resume", tmp_path / "{}-{}".format(*case)]
                                      for case in resumable])

    def resumed(case, code):
        mode, k = case
        folder = tmp_path / f"{mode}-{k}"
        if case in empty:
            assert not (folder / "state.npz").exists()
            one_line(here("--resume", folder), 2, "state.npz")
            assert entries(folder) == before[case]
            r = here("--iters", ITERS, "--workers", 1, "--out", folder, *TINY)
            if mode == "tear":                 # its temporary file: not a new folder
                one_line(r, 2, folder)
                assert entries(folder) == before[case]
            else:                              # an empty folder: --out takes it, same run
                assert before[case] == {} and r.returncode == 0, r.stderr
                assert_same_run(folder, reference)
            return
        assert code == 0, (tmp_path / f"resume-{mode}-{k}.err").read_text()[-2000:]
        assert_same_run(folder, reference)
        assert iteration(folder) == ITERS
        assert {"state.npz", "policy.npz", "results.json"} <= set(os.listdir(folder))

    codes = dict(zip(resumable, codes))
    failed = [f"{mode} {k} ({writes[k - 1] if k else 'before any write'}): {error!r}"
              for mode, k in cases
              if (error := catch(resumed, (mode, k), codes.get((mode, k))))]
    assert not failed, "\n".join(failed)


def forked(driver, tmp_path, runs):
    """The exit codes of `python ailrs.py ARGS` for each [MODE, K, LOG, *ARGS] of `runs` (its
    stderr in LOG.err), each a fork of one of two driver processes that share them out."""
    procs = []
    for half in (0, 1):
        lines = tmp_path / f"lines-{runs[0][0]}-{half}"          # one file per MODE, half
        lines.write_text("".join(shlex.join(map(str, run)) + "\n" for run in runs[half::2]))
        procs.append(subprocess.Popen(driver("each", lines, os.devnull), cwd=ROOT, text=True,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE))
    outputs = [proc.communicate(timeout=120) for proc in procs]
    for proc, (_, stderr) in zip(procs, outputs):
        assert proc.returncode == 0, stderr[-3000:]
    halves = [[int(code) for code in stdout.split()] for stdout, _ in outputs]
    codes = [None] * len(runs)
    codes[0::2], codes[1::2] = halves
    return codes


def catch(function, *args):
    try:
        function(*args)
    except Exception as error:                 # an assertion, a timeout
        return error
    return None


@pytest.mark.parametrize("mode", ["sigint", "sigint-in-a-finalizer"])
def test_ctrl_c_in_iteration_1_prints_a_resume_that_finishes_the_same_run(driver, reference,
                                                                          tmp_path, mode):
    # Also when it comes while a finalizer runs (pymunk frees its spaces in one), where an
    # exception raised is printed and dropped: the run must stop all the same.
    folder = tmp_path / "run"
    r = drive(driver(mode, 0, tmp_path / "log", "--iters", ITERS, "--workers", 1,
                     "--out", folder, *TINY))
    assert r.returncode == 130, r.stderr
    assert "Traceback" not in r.stderr and iteration(folder) == 0
    command = resume_command(r.stdout + r.stderr)
    assert "--resume" in command and str(folder) in command
    resumed = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert resumed.returncode == 0, resumed.stderr
    assert_same_run(folder, reference)


def test_sigterm_in_the_final_evaluation_ends_within_3_s(driver, tmp_path):
    # 300 held-out episodes a policy take far longer than 3 s.
    folder, log = tmp_path / "run", tmp_path / "log"
    proc = subprocess.Popen(driver("mark", 2, log, "--iters", 1, "--workers", 1, "--out",
                                   folder, *TINY, "--eval-episodes", 300), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for(Path(f"{log}.mark").exists, 60), "the run never reached iteration 1"
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=3)
    finally:
        proc.kill()
        proc.communicate()
    assert proc.returncode == 143, stderr
    assert "Traceback" not in stderr and iteration(folder) == 1
    command = resume_command(stdout + stderr)
    assert "--eval" in command and str(folder) in command


def wait_for(predicate, seconds):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


# ------------------------------------------------------------------ workers, start methods
@pytest.mark.parametrize("method", METHODS[1:])
def test_workers_under_any_start_method_give_the_single_process_run(driver, reference,
                                                                    tmp_path, method):
    folder = tmp_path / "run"
    r = drive(driver("start", METHODS.index(method), tmp_path / "log", "--iters", ITERS,
                     "--workers", 2, "--out", folder, *TINY))
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert_same_run(folder, reference)


def descendants(pid):
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            kids = [int(word) for word in f.read().split()]
    except OSError:
        return []
    return kids + [grandchild for kid in kids for grandchild in descendants(kid)]


def alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("method", METHODS[:2])     # spawn's workers are the trainer's own
def test_workers_end_within_3_s_of_the_trainers_sigkill(driver, tmp_path, method):
    folder = tmp_path / "run"
    proc = subprocess.Popen(driver("start", METHODS.index(method), tmp_path / "log", "--iters",
                                   10**6, "--workers", 2, "--out", folder, *TINY), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        assert wait_for(lambda: (folder / "progress.csv").exists() and
                        len((folder / "progress.csv").read_text().splitlines()) >= 3, 60)
        workers = descendants(proc.pid)
        assert len(workers) >= 2, workers
        proc.kill()
        killed = time.monotonic()
        proc.wait(timeout=10)
        assert wait_for(lambda: not any(alive(pid) for pid in workers),
                        3 - (time.monotonic() - killed)), \
            "a worker outlived its trainer by 3 s"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)    # the whole group, should anything be left
        proc.communicate()


# ------------------------------------------------------------------ the run folder
def test_a_second_writer_is_refused_while_the_first_runs(tmp_path):
    folder = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "ailrs.py", "--iters", str(10**6), "--workers",
                              "1", "--out", str(folder), *TINY], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for((folder / "progress.csv").exists, 60)
        one_line(here("--resume", folder, "--iters", 3), 1, folder)
        assert first.poll() is None            # the first writer goes on
    finally:
        first.kill()
        first.communicate()
    # Its writer dead, the folder is free at once: nothing stale is left to judge.
    r = here("--resume", folder, "--iters", iteration(folder) + 1)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("kind", ["a file", "a folder with a file", "a finished run",
                                  "a link to a file", "a dangling link"])
def test_an_out_that_exists_is_refused_in_one_line_and_left(tmp_path, reference, kind):
    out, user = tmp_path / "out", tmp_path / "notes.txt"
    user.write_text("a user's notes\n")
    if kind == "a file":
        shutil.copy(user, out)
    elif kind == "a folder with a file":
        out.mkdir()
        shutil.copy(user, out / "notes.txt")
    elif kind == "a finished run":
        shutil.copytree(reference, out)
    else:
        out.symlink_to(user if kind == "a link to a file" else tmp_path / "missing")
    before = entries(tmp_path)
    one_line(here("--iters", 1, "--workers", 1, "--out", out, *TINY), 2, out)
    assert entries(tmp_path) == before


def plant_links(folder, elsewhere):
    """Each file of a run folder becomes a link to a user's file elsewhere (a copy of it)."""
    elsewhere.mkdir()
    for path in sorted(folder.iterdir()):
        os.replace(path, elsewhere / path.name)
        path.symlink_to(elsewhere / path.name)
    return entries(elsewhere)


def test_links_planted_in_a_run_folder_are_never_written_through(run_copy, tmp_path):
    users = plant_links(run_copy, tmp_path / "users")
    for args in (["--resume", run_copy, "--iters", ITERS + 1], ["--eval", run_copy]):
        r = here(*args)
        assert r.returncode in (0, 1, 2) and "Traceback" not in r.stderr, r.stderr
        assert entries(tmp_path / "users") == users
    demos = tmp_path / "demos.npz"             # expert.py's --out never replaces a file
    demos.symlink_to(tmp_path / "users" / "demos.npz")
    r = run_here("expert.py", "--episodes", "1", "--n-rays", "4", "--out", demos, timeout=60)
    assert r.returncode != 0
    one_line(r, r.returncode, "demos.npz")
    assert entries(tmp_path / "users") == users and demos.is_symlink()


# ------------------------------------------------------------------ state.npz, the one truth
def report(folder):
    """--eval's table and figures: the rows of expert, ailrs and bc."""
    r = here("--eval", folder)
    assert r.returncode == 0, r.stderr
    rows = [line for line in r.stdout.splitlines()
            if line.split()[:1] in (["expert"], ["ailrs"], ["bc"])]
    assert len(rows) >= 3, r.stdout
    return rows


def test_eval_reports_the_checkpoints_policy_whatever_else_the_folder_holds(run_copy,
                                                                           tmp_path):
    other = tmp_path / "other"                 # another run of the same sizes, another seed
    r = here("--iters", ITERS, "--workers", 1, "--seed", 1, "--out", other, *TINY)
    assert r.returncode == 0, r.stderr
    expected = report(run_copy)
    assert report(other) != expected           # the two runs' reports differ
    for name in ("policy.npz", "config.json"):
        shutil.copy(other / name, run_copy / name)
    (run_copy / "demos.npz").unlink()
    assert report(run_copy) == expected
    shutil.copy(other / "demos.npz", run_copy / "demos.npz")
    assert report(run_copy) == expected


def damage(path, how):
    if how == "a fifo":
        path.unlink()
        os.mkfifo(path)
        return
    if how == "truncated":
        path.write_bytes(path.read_bytes()[:-100])
        return
    with np.load(path, allow_pickle=False) as f:
        arrays = {key: f[key] for key in f.files}
    if how == "theta missing":
        del arrays["theta"]
    elif how == "theta of another shape":
        arrays["theta"] = arrays["theta"][:, :-1]
    elif how == "theta pickled":
        arrays["theta"] = np.array([None], dtype=object)
    elif how == "theta not finite":
        arrays["theta"] = np.full_like(arrays["theta"], np.nan)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


@pytest.mark.parametrize("how, mode", [
    ("truncated", "--eval"), ("a fifo", "--resume"), ("theta missing", "--eval"),
    ("theta of another shape", "--resume"), ("theta pickled", "--eval"),
    ("theta not finite", "--resume")])
def test_a_damaged_checkpoint_is_refused_in_one_line_and_left(run_copy, how, mode):
    damage(run_copy / "state.npz", how)
    before = entries(run_copy)
    args = [mode, run_copy] + (["--iters", ITERS + 1] if mode == "--resume" else [])
    one_line(here(*args, timeout=30), 2, "state.npz")
    assert entries(run_copy) == before


@pytest.mark.parametrize("flag", [["--seed", "3"], ["--n-rays", "8"]])
def test_resume_refuses_to_change_a_setting_in_one_line(run_copy, flag):
    before = entries(run_copy)
    line = one_line(here("--resume", run_copy, "--iters", ITERS + 1, *flag), 2)
    assert flag[0] in line or flag[0][2:].replace("-", "_") in line, line
    assert entries(run_copy) == before


def test_resume_may_change_iters_and_workers_and_gives_the_same_run(reference, tmp_path):
    folder = tmp_path / "run"
    assert here("--iters", 1, "--workers", 1, "--out", folder, *TINY).returncode == 0
    r = ailrs("--resume", folder, "--iters", ITERS, "--workers", 2)
    assert r.returncode == 0, r.stderr
    assert_same_run(folder, reference)


# ------------------------------------------------------------------ any machine, any locale
@pytest.mark.parametrize("locale", [{"PYTHONIOENCODING": "ascii"},
                                    {"LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0"}])
def test_an_ascii_output_never_ends_a_command(tmp_path, locale):
    env = {**os.environ, **locale}
    env.pop("PYTHONIOENCODING", None) if "LC_ALL" in locale else None
    r = ailrs("--iters", 1, "--workers", 1, "--out", tmp_path / "rün-θ", *TINY, env=env)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert "?" in r.stdout                     # θ, ± and ü as "?"
    one_line(ailrs("--out", tmp_path / "rün-θ", env=env), 2, "r")   # its name in the line


@pytest.mark.parametrize("workers", [1, 2])
def test_out_of_memory_in_training_is_one_line(driver, tmp_path, workers):
    # Under an address-space limit of 512 MiB more than the process had, iteration 1 (in the
    # trainer, or in a worker) asks numpy for 2 GiB.
    folder = tmp_path / "run"
    r = drive(driver("oom", 0, tmp_path / "log", "--iters", ITERS, "--workers", workers,
                     "--out", folder, *TINY))
    assert "memory" in one_line(r, 1).lower()
    assert iteration(folder) == 0              # the checkpoint before it is whole


@pytest.mark.parametrize("size", [dict(n_rays=10**9), dict(vehicles=10**9),
                                  dict(lanes=10**9)])
def test_a_highway_beyond_its_bounds_is_a_value_error_allocating_nothing(size):
    from highway import Highway
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=next(iter(size))):
            Highway(**size)
        assert tracemalloc.get_traced_memory()[1] < 2**20
    finally:
        tracemalloc.stop()
