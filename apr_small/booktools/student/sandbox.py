"""Run a submission's notebooks in a sandbox: bubblewrap, resource limits, an unprivileged user.

:func:`run_submission` copies the notebooks into a private folder and executes them there
with :mod:`~apr_small.booktools.student.sandboxed_run`, inside ``bwrap`` (bubblewrap):

* the file system is a new, empty root with read-only binds of only what Python needs:
  ``/usr`` (and ``/bin``, ``/lib*`` as links or binds), a few files of ``/etc`` (the
  dynamic linker's cache, the time zone, fonts), the interpreter's prefixes and the installed
  ``apr_small`` package at its own path (the package's folder only: an editable install's
  repository, with ``book/`` and ``chapters/``, stays unseen); the submission's folder
  ``/submission`` read-write (holding ``HOME``, a private empty ``APR_SMALL_HOME`` and
  ``APR_RESULTS_DIR``); a private ``/tmp`` of at most :attr:`Limits.tmp_bytes`. The course
  (``source/`` with the solutions, the gradebook, other submissions) is not there;
* new pid, network (loopback only, for the kernel), IPC and UTS namespaces, a new session,
  and ``--die-with-parent``: when the notebook ends, or the grader kills ``bwrap`` at the
  time limit, every process of the submission dies with the namespace's init, including
  daemons that called ``setsid``;
* resource limits (:class:`Limits`): memory (``RLIMIT_DATA``, per process), CPU seconds,
  processes (``RLIMIT_NPROC``) and file size; no core dumps;
* as root, ``bwrap`` sets the sandbox up and ``setpriv`` then drops to the user ``nobody``
  (65534) with no capabilities, since the kernel does not apply ``RLIMIT_NPROC`` to root;
  the folder is given to that user. As another user, ``bwrap`` runs unprivileged, in a new
  user namespace, with that user's own ids.

Where ``bwrap`` is missing or does not work, :func:`check_sandbox` raises
:class:`SandboxUnavailable` naming the package to install. ``sandbox=False`` runs the same
command without isolation (the limits, a private folder and a process group only), for a
machine that has none: the caller warns.

Everything the sandbox writes is read back with size limits and without following links.
"""

from __future__ import annotations

import os
import resource
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import nbformat

from ...config import child_env
from . import sandboxed_run

INSTALL = "install bubblewrap (apt install bubblewrap; dnf install bubblewrap)"
SANDBOX_UID = 65534                  # nobody
BOX = "/submission"                  # the submission's folder inside the sandbox
RECORD = ".grading/record.jsonl"     # relative to the folder
EXECUTED = ".grading"                # the executed notebooks
ETC = ("/etc/ld.so.cache", "/etc/ld.so.conf", "/etc/ld.so.conf.d", "/etc/localtime", "/etc/fonts")
MAX_NOTEBOOK_BYTES = 32 << 20        # a submitted or executed notebook


class SandboxUnavailable(RuntimeError):
    """No working sandbox on this machine: the message says what to install, or why it failed."""


@dataclass(frozen=True)
class Limits:
    """What one submission may use. ``cpu_seconds=None``: twice the notebook's time limit."""

    memory_bytes: int = 4 << 30      # RLIMIT_DATA of each process: an 8 GB array fails
    processes: int = 512             # RLIMIT_NPROC: tasks (threads count) of the sandbox's user
    file_bytes: int = 256 << 20      # RLIMIT_FSIZE: the largest file it may write
    tmp_bytes: int = 512 << 20       # the private /tmp (and /dev/shm)
    cpu_seconds: int | None = None   # RLIMIT_CPU of each process

    def describe(self) -> str:
        return (f"at most {self.memory_bytes / 2**30:g} GiB of memory per process, {self.processes} processes "
                f"and files of {self.file_bytes >> 20} MB")


@dataclass
class SandboxRun:
    """What came back from one submission's run (all of it written by untrusted code).

    ``executed``: notebook name -> the executed notebook (None: none came back, or unreadable);
    ``record``: the grading record's bytes (None: over the size limit); ``timed_out``: the grader
    stopped it at the notebook time limit; ``problems``: what the grader found wrong in what
    came back.
    """

    executed: dict[str, nbformat.NotebookNode | None]
    record: bytes | None
    timed_out: bool
    returncode: int | None
    seconds: float
    sandboxed: bool
    problems: list[str] = field(default_factory=list)


def _is_root() -> bool:
    return os.geteuid() == 0


def find_bwrap(bwrap: str = "bwrap") -> str:
    """The path of ``bwrap``, or :class:`SandboxUnavailable` naming the package to install."""
    path = shutil.which(bwrap)
    if path is None:
        raise SandboxUnavailable(f"bubblewrap ({bwrap}) is not installed: {INSTALL}, or grade with --no-sandbox "
                                 "(student code then runs unisolated, with your permissions)")
    return path


def _features(bwrap: str) -> set[str]:
    try:
        text = subprocess.run([bwrap, "--help"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return set()
    return {opt for opt in ("--size", "--disable-userns", "--perms") if opt in text}


def _read_only_paths() -> list[str]:
    """The host folders the sandbox sees read-only: ``/usr``, Python's prefixes, the package."""
    import apr_small

    paths = ["/usr"]
    for p in (sys.prefix, sys.exec_prefix, sys.base_prefix, sys.base_exec_prefix):
        paths += [os.path.abspath(p), os.path.realpath(p)]
    executable = os.path.realpath(sys.executable)
    paths.append(str(Path(apr_small.__file__).resolve().parent))
    out: list[str] = []
    for p in sorted(set(paths), key=len):
        if not any(p == q or p.startswith(q.rstrip("/") + "/") for q in out):
            out.append(p)
    if not any(executable.startswith(q.rstrip("/") + "/") for q in out):
        out.append(os.path.dirname(executable))
    return out


def _ancestors(paths: list[str]) -> list[str]:
    found: list[str] = []
    for p in paths:
        parts = Path(p).parts
        for i in range(2, len(parts)):
            a = str(Path(*parts[:i]))
            if a not in found and not any(a == q or a.startswith(q.rstrip("/") + "/") for q in paths):
                found.append(a)
    return found


def bwrap_command(bwrap: str, box: Path, command: list[str], env: dict[str, str], limits: Limits,
                  forbidden: list[Path] = ()) -> list[str]:
    """The ``bwrap`` command line that runs ``command`` in ``box`` (bound at :data:`BOX`) with ``env``.

    ``forbidden``: folders that must stay unseen (the course); a read-only bind that would
    show one raises :class:`SandboxUnavailable`.
    """
    features = _features(bwrap)
    ro = _read_only_paths()
    for folder in forbidden:
        folder = str(Path(folder).resolve())
        for p in ro:
            if folder == p or folder.startswith(p.rstrip("/") + "/"):
                raise SandboxUnavailable(f"the sandbox would show {folder} to student code: it lies inside {p} (Python's "
                                         "environment or the apr_small package); move the course elsewhere")
    if _is_root():
        setpriv = shutil.which("setpriv")
        if setpriv is None:
            raise SandboxUnavailable("grading as root needs setpriv (util-linux) to drop to an unprivileged user in "
                                     "the sandbox; install util-linux, or grade as another user")
        args = [bwrap, "--unshare-ipc", "--unshare-pid", "--unshare-net", "--unshare-uts", "--unshare-cgroup-try",
                "--cap-drop", "ALL", "--cap-add", "CAP_SETUID", "--cap-add", "CAP_SETGID", "--cap-add", "CAP_SETPCAP"]
    else:
        setpriv = None
        args = [bwrap, "--unshare-all", "--unshare-user"]
        if "--disable-userns" in features:
            args.append("--disable-userns")
    args += ["--die-with-parent", "--new-session"]
    # the private /tmp and /dev/shm first: a prefix that lives under /tmp (a checkout's .venv there)
    # is then bound on top of the empty tmpfs instead of being hidden by it
    args += ["--proc", "/proc", "--dev", "/dev"]
    for tmpfs in ("/tmp", "/dev/shm"):
        args += (["--size", str(limits.tmp_bytes)] if "--size" in features else []) + ["--tmpfs", tmpfs]
    for a in _ancestors(ro + [BOX]):
        args += (["--perms", "0755"] if "--perms" in features else []) + ["--dir", a]
    for p in ro:
        args += ["--ro-bind", p, p]
    for top in ("/bin", "/sbin", "/lib", "/lib32", "/lib64", "/libx32"):
        if os.path.islink(top):
            args += ["--symlink", os.readlink(top), top]
        elif os.path.isdir(top):
            args += ["--ro-bind", top, top]
    for p in ETC:
        args += ["--ro-bind-try", p, p]
    args += ["--bind", str(box), BOX, "--chdir", BOX, "--clearenv"]
    for key, value in env.items():
        args += ["--setenv", key, value]
    if setpriv:
        args += ["--", setpriv, f"--reuid={SANDBOX_UID}", f"--regid={SANDBOX_UID}", "--clear-groups",
                 "--inh-caps=-all", "--bounding-set=-all", "--"]
    else:
        args.append("--")
    return args + command


def _tasks_of(uid: int) -> int:
    """How many tasks (processes and threads) the user ``uid`` runs now."""
    n = 0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            status = Path(f"/proc/{entry}/status").read_text()
        except OSError:
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        if fields.get("Uid", "").split()[:1] == [str(uid)]:
            n += int(fields.get("Threads", "1").strip() or 1)
    return n


def _limiter(limits: Limits, cpu_seconds: int, processes: int):
    """A ``preexec_fn`` that lowers this process's limits (never raises a hard limit)."""

    def lower(which: int, value: int) -> None:
        soft, hard = resource.getrlimit(which)
        value = value if hard == resource.RLIM_INFINITY else min(value, hard)
        resource.setrlimit(which, (value, value))

    def apply() -> None:
        lower(resource.RLIMIT_DATA, limits.memory_bytes)
        lower(resource.RLIMIT_NPROC, processes)
        lower(resource.RLIMIT_FSIZE, limits.file_bytes)
        lower(resource.RLIMIT_CPU, cpu_seconds)
        lower(resource.RLIMIT_CORE, 0)

    return apply


def _sandbox_env(box_inside: str, budget: str) -> dict[str, str]:
    home = f"{box_inside}/.home"
    bin_dir = os.path.dirname(sys.executable)
    return child_env({}, PATH=os.pathsep.join([bin_dir, "/usr/local/bin", "/usr/bin", "/bin"]), HOME=home,
                     USER="student", LOGNAME="student", LANG="C.UTF-8", MPLBACKEND="Agg",
                     PYTHONDONTWRITEBYTECODE="1", JUPYTER_PLATFORM_DIRS="1", APR_BUDGET=budget,
                     APR_SMALL_HOME=f"{home}/apr_small", APR_RESULTS_DIR=f"{home}/results",
                     APR_GRADE_RECORD=f"{box_inside}/{RECORD}")


def check_sandbox(bwrap: str = "bwrap", forbidden: list[Path] = ()) -> str:
    """A trial run of the sandbox (Python imports ``apr_small`` in it); its ``bwrap`` path, or
    :class:`SandboxUnavailable` with the reason and what to install."""
    path = find_bwrap(bwrap)
    with tempfile.TemporaryDirectory(prefix="apr_sandbox_check_") as tmp:
        box = Path(tmp) / "box"
        box.mkdir()
        if _is_root():
            os.chown(box, SANDBOX_UID, SANDBOX_UID)
        command = [sys.executable, "-c", "import apr_small, os; open('ok', 'w').write(str(os.getuid()))"]
        args = bwrap_command(path, box, command, _sandbox_env(BOX, "smoke"), Limits(), forbidden)
        try:
            proc = subprocess.run(args, capture_output=True, text=True, timeout=120, preexec_fn=_limiter(
                Limits(), 120, Limits().processes + _tasks_of(SANDBOX_UID if _is_root() else os.getuid())))
        except (OSError, subprocess.SubprocessError) as err:
            raise SandboxUnavailable(f"bubblewrap ({path}) does not run here ({err}): {INSTALL}, or grade with "
                                     "--no-sandbox") from None
        ok = box / "ok"
        if proc.returncode != 0 or not ok.is_file():
            why = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
            raise SandboxUnavailable(f"bubblewrap ({path}) does not work here: {why}. It needs unprivileged user "
                                     "namespaces, or root; or grade with --no-sandbox")
        if _is_root() and ok.read_text() != str(SANDBOX_UID):
            raise SandboxUnavailable("the sandbox did not drop root: refusing to grade")
    return path


def _open_in(box: Path, relative: str) -> int | None:
    """A read-only descriptor of the regular file ``box/relative``, following no link; None if there is none."""
    fd = os.open(box, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW)
    try:
        parts = relative.split("/")
        for part in parts[:-1]:
            try:
                nfd = os.open(part, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW, dir_fd=fd)
            except OSError:
                return None
            os.close(fd)
            fd = nfd
        try:
            f = os.open(parts[-1], os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK, dir_fd=fd)
        except OSError:
            return None
        if not stat.S_ISREG(os.fstat(f).st_mode):
            os.close(f)
            return None
        return f
    finally:
        os.close(fd)


def read_back(box: Path, relative: str, limit: int) -> bytes | None:
    """The bytes of ``box/relative`` (a regular file, no link followed); None if there is none.

    Raises ``ValueError`` when it is larger than ``limit``.
    """
    f = _open_in(box, relative)
    if f is None:
        return None
    with os.fdopen(f, "rb") as fh:
        data = fh.read(limit + 1)
    if len(data) > limit:
        raise ValueError(f"{relative} is larger than {limit >> 20} MB")
    return data


def _remove(path: Path) -> None:
    def unlock(func, p, _exc):
        try:
            os.chmod(os.path.dirname(p), 0o700)
            os.chmod(p, 0o700)
            func(p)
        except OSError:
            pass

    shutil.rmtree(path, onerror=unlock)


def run_submission(notebooks: dict[str, nbformat.NotebookNode], *, timeout: float, cell_timeout: int,
                   budget: str, limits: Limits = Limits(), sandbox: bool = True, bwrap: str = "bwrap",
                   forbidden: list[Path] = ()) -> SandboxRun:
    """Execute ``notebooks`` (name -> notebook) in a sandbox; see the module's docstring.

    ``timeout``: seconds for the whole run (the grader then kills it); ``cell_timeout``: seconds
    per cell (interrupted by the runner); ``budget``: ``APR_BUDGET`` inside; ``sandbox=False``:
    no isolation (limits and a process group only).
    """
    cpu = limits.cpu_seconds or int(2 * timeout) + 60
    tmp = Path(tempfile.mkdtemp(prefix="apr_grade_"))
    box = tmp / "box"
    try:
        for sub in ("", ".grading", ".home"):
            (box / sub).mkdir(parents=True, exist_ok=True)
        for name, nb in notebooks.items():
            nbformat.write(nb, box / f"{name}.ipynb")
        inside = BOX if sandbox else str(box)
        runner = [sys.executable, "-I", str(Path(sandboxed_run.__file__).resolve()),
                  "--record", f"{inside}/{RECORD}", "--out", f"{inside}/{EXECUTED}", "--cell-timeout",
                  str(int(cell_timeout)), *[f"{inside}/{name}.ipynb" for name in notebooks]]
        env = _sandbox_env(inside, budget)
        if sandbox:
            if _is_root():
                for root, dirs, files in os.walk(box):
                    for name in [root, *[os.path.join(root, n) for n in dirs + files]]:
                        os.chown(name, SANDBOX_UID, SANDBOX_UID, follow_symlinks=False)
            # RLIMIT_NPROC counts every task of the user: add those it runs already
            processes = limits.processes + _tasks_of(SANDBOX_UID if _is_root() else os.getuid())
            args = bwrap_command(find_bwrap(bwrap), box, runner + ["--sweep"], env, limits, forbidden)
            popen_env = child_env({}, PATH=os.pathsep.join(["/usr/bin", "/bin"]))
        else:
            processes = limits.processes + _tasks_of(os.getuid())
            args, popen_env = runner, env
        start = time.monotonic()
        proc = subprocess.Popen(args, cwd=box, env=popen_env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True,
                                preexec_fn=_limiter(limits, cpu, processes))
        timed_out = False
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
        finally:
            if proc.poll() is None or not sandbox:
                try:  # the whole process group (bwrap takes its pid namespace with it)
                    os.killpg(proc.pid, signal.SIGKILL)
                except OSError:
                    pass
            proc.wait()
        seconds = time.monotonic() - start
        problems: list[str] = []
        record: bytes | None
        try:
            record = read_back(box, RECORD, _record_limit()) or b""
        except ValueError as err:
            record, problems = None, [f"the grading record {err}: no check could be graded"]
        executed: dict[str, nbformat.NotebookNode | None] = {}
        for name in notebooks:
            try:
                data = read_back(box, f"{EXECUTED}/{name}.ipynb", MAX_NOTEBOOK_BYTES)
                executed[name] = None if data is None else nbformat.reads(data.decode("utf-8"), as_version=4)
                if executed[name] is not None:
                    nbformat.validate(executed[name])
            except Exception as err:  # oversized, not JSON, not a notebook
                executed[name] = None
                problems.append(f"the executed notebook {name}.ipynb could not be read back ({str(err)[:200]})")
        return SandboxRun(executed, record, timed_out, proc.returncode, seconds, sandbox, problems)
    finally:
        _remove(tmp)


def _record_limit() -> int:
    from ...exercises.record import MAX_RECORD_BYTES

    return MAX_RECORD_BYTES
