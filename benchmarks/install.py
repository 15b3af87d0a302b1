"""The robot install against the full one (``policylib bench install``).

The robot install is ``pip install policylib`` without extras: what ``policylib serve``, the
store commands and the supervisor need, without torch, SB3, gymnasium, Meta-World or MuJoCo.
The benchmark builds it from this checkout's package sources (:func:`source_copy`, the files
``docker/Dockerfile`` copies) into a fresh virtual environment (or the one given), and compares
it with the full install, the environment the benchmark runs in (``sys.prefix``):

* installed size: the bytes of the regular files under ``site-packages`` and under the whole
  environment (:func:`tree_size`; hard links once, symbolic links not followed);
* whether ``torch`` is importable in the environment, and whether the ``serve`` process maps
  any of torch's files;
* ``policylib serve`` start-up time: the wall time from the start of
  ``python -m policylib serve --store STORE --listen tcp/127.0.0.1:PORT --task TASK`` until the
  server answers its first ``status`` query on loopback (:func:`startup`). ``STORE`` is a fresh
  copy of a store seeded with the shipped library, ``TASK`` its first task, so the answer means
  that the server is ready to act. The starts alternate between the two installs, one untimed
  start of each first (:data:`WARMUP`); the median and p99 come from
  :func:`policylib.stats.percentiles`.

The results are printed as a table and written to the ``install`` section of
``docs/benchmarks.md`` (:mod:`benchmarks.install_report`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from benchmarks.common import BENCH_MD, machine_info, machine_note, stop_processes
from benchmarks.install_report import DEFAULT_NOTE, FULL, ROBOT, print_install_table
from benchmarks.render import publish
from policylib.errors import ConfigError, NotReachable, PolicylibError, ServiceTimeout
from policylib.stats import percentiles

log = logging.getLogger(__name__)

__all__ = [
    "FULL",
    "ROBOT",
    "WARMUP",
    "TreeSize",
    "Venv",
    "describe",
    "make_robot_venv",
    "measure_startups",
    "run_install_bench",
    "seeded_store",
    "source_copy",
    "startup",
    "summarize",
    "tree_size",
]

#: Untimed ``serve`` starts of each install before the timed ones.
WARMUP = 1
#: Seconds between two start-up probes (a client-mode session to the server's endpoint, then ``status``).
POLL_S = 0.02
#: Seconds a probe's ``status`` query waits for its reply.
STATUS_TIMEOUT_S = 1.0
#: Seconds a ``serve`` start may take before the benchmark gives up.
START_TIMEOUT_S = 120.0
#: What of a checkout a robot install is built from (what docker/Dockerfile copies of the package).
SOURCE_ITEMS = ("pyproject.toml", "README.md", "policylib", "adapters_store", "supervisor")
#: The working directories of a store (never part of the shipped library).
_STORE_WORKDIRS = {"tmp", "locks", "quarantine", "runtime"}
#: Variables that would make a subprocess import something else than its environment's install.
_ENV_DROP = ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP")
_MIB = 2**20

#: Run by each environment's interpreter: where its site-packages and policylib are, and its torch.
_PROBE = """
import json, sys, sysconfig
paths = sysconfig.get_paths()
out = {"python": sys.version.split()[0], "prefix": sys.prefix,
       "site": sorted({paths["purelib"], paths["platlib"]})}
try:
    import policylib
    out["policylib"] = policylib.__file__
except ImportError:
    out["policylib"] = None
try:
    import torch
    out["torch"] = torch.__version__
except ImportError:
    out["torch"] = None
print(json.dumps(out))
"""


class TreeSize(NamedTuple):
    """Size of the regular files under a directory (:func:`tree_size`)."""

    #: sum of the files' sizes
    bytes: int
    #: number of files
    files: int


class Venv(NamedTuple):
    """A Python environment to measure."""

    #: its ``sys.prefix``
    prefix: Path
    #: its interpreter
    python: Path


# --------------------------------------------------------------------------- sizes


def tree_size(root: Path) -> TreeSize:
    """The bytes and number of the regular files under ``root``.

    Symbolic links are neither followed nor counted; a file with several hard links counts once.

    :param root: a directory (a missing one has size 0).
    :return: the :class:`TreeSize`.
    """
    seen: set[tuple[int, int]] = set()
    total = files = 0
    for dirpath, _dirs, names in os.walk(root, followlinks=False):
        for name in names:
            with contextlib.suppress(OSError):
                st = os.lstat(os.path.join(dirpath, name))
                if stat.S_ISREG(st.st_mode) and (st.st_dev, st.st_ino) not in seen:
                    seen.add((st.st_dev, st.st_ino))
                    total += st.st_size
                    files += 1
    return TreeSize(total, files)


def largest_entries(site: Path, k: int = 5) -> list[tuple[str, int]]:
    """The ``k`` largest top-level entries (packages, modules, ``.dist-info``) of a site-packages directory.

    :param site: the directory.
    :param k: how many.
    :return: ``[(name, bytes), ...]``, largest first.
    """
    sizes = []
    for entry in Path(site).iterdir():
        if entry.is_symlink():
            continue
        size = tree_size(entry).bytes if entry.is_dir() else entry.stat().st_size
        sizes.append((entry.name, size))
    return sorted(sizes, key=lambda s: -s[1])[:k]


# --------------------------------------------------------------------------- the environments


def venv_python(prefix: Path) -> Path:
    """The interpreter of the virtual environment at ``prefix``."""
    return Path(prefix) / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def clean_env() -> dict[str, str]:
    """This process's environment without what would redirect a subprocess's imports (``PYTHONPATH``, ...)."""
    return {k: v for k, v in os.environ.items() if k not in _ENV_DROP}


def _check_run(cmd: list[str], what: str, **kwargs: Any) -> subprocess.CompletedProcess:
    """``subprocess.run(cmd)``, its output captured; a failure raises with the output's tail.

    :raises PolicylibError: the command failed.
    """
    proc = subprocess.run(cmd, capture_output=True, text=True, env=clean_env(), **kwargs)
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr).strip()[-2000:]
        raise PolicylibError(f"{what} failed (exit code {proc.returncode}): {tail}")
    return proc


def source_copy(repo: Path, dest: Path) -> Path:
    """Copy the package sources of the checkout ``repo`` (:data:`SOURCE_ITEMS`) to ``dest``.

    Left out: ``__pycache__``, compiled files and the shipped store's working directories, so
    the copy holds what a fresh clone holds and no build output of an earlier install.

    :param repo: the checkout (holds ``pyproject.toml``).
    :param dest: a directory that does not exist yet.
    :raises PolicylibError: ``repo`` is not a policylib checkout.
    :return: ``dest``.
    """
    repo, dest = Path(repo), Path(dest)
    if not (repo / "pyproject.toml").is_file():
        raise PolicylibError(f"{repo} is not a policylib checkout (no pyproject.toml)")

    def ignore(directory: str, names: list[str]) -> set[str]:
        drop = {n for n in names if n == "__pycache__" or n.endswith((".pyc", ".pyo"))}
        if Path(directory).name == "store" and Path(directory).parent.name == "data":
            drop |= _STORE_WORKDIRS.intersection(names)
        return drop

    dest.mkdir(parents=True)
    for item in SOURCE_ITEMS:
        src = repo / item
        if src.is_dir():
            shutil.copytree(src, dest / item, ignore=ignore)
        elif src.is_file():
            shutil.copy2(src, dest / item)
    return dest


def make_robot_venv(venv: Path, repo: Path, workdir: Path) -> float:
    """Make ``venv`` a robot install: create it if it has no interpreter, then ``pip install`` the
    package sources of ``repo`` (no extras) into it.

    :param venv: the environment's directory.
    :param repo: the checkout to install.
    :param workdir: a scratch directory (the sources are copied there first, see :func:`source_copy`).
    :raises PolicylibError: the environment cannot be created or the install fails.
    :return: seconds the ``pip install`` took.
    """
    venv = Path(venv)
    if not venv_python(venv).exists():
        log.info("creating the virtual environment %s", venv)
        _check_run([sys.executable, "-m", "venv", str(venv)], f"python -m venv {venv}")
    src = source_copy(repo, Path(workdir) / "source")
    log.info("pip install %s into %s (the robot install; downloads its dependencies)", repo, venv)
    t0 = time.perf_counter()
    pip = [str(venv_python(venv)), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", str(src)]
    _check_run(pip, "pip install of the robot install", cwd=workdir)
    return time.perf_counter() - t0


def describe(env: Venv, workdir: Path) -> dict[str, Any]:
    """What an environment holds: its Python, where it imports policylib from, torch, and sizes.

    :param env: the environment.
    :param workdir: the directory the probe runs in (not a checkout, so that ``policylib`` comes
        from the environment's install).
    :raises PolicylibError: the probe fails, or the environment has no policylib.
    :return: ``python``, ``prefix``, ``policylib`` (its ``__init__`` file), ``torch`` (its
        version, or ``None``), ``site_bytes``/``site_files`` (site-packages), ``venv_bytes``/
        ``venv_files`` (the whole environment) and ``largest`` (:func:`largest_entries`).
    """
    out = _check_run([str(env.python), "-c", _PROBE], f"the probe of {env.prefix}", cwd=workdir)
    info = json.loads(out.stdout.strip().splitlines()[-1])
    if info["policylib"] is None:
        raise PolicylibError(f"policylib is not installed in {env.prefix}")
    sites = [Path(s) for s in info["site"] if Path(s).is_dir()]
    site = [tree_size(s) for s in sites]
    whole = tree_size(env.prefix)
    info.update(
        site_bytes=sum(s.bytes for s in site),
        site_files=sum(s.files for s in site),
        venv_bytes=whole.bytes,
        venv_files=whole.files,
        largest=sorted((e for s in sites for e in largest_entries(s)), key=lambda e: -e[1])[:5],
    )
    return info


# --------------------------------------------------------------------------- start-up


def seeded_store(dest: Path) -> tuple[Path, str]:
    """A store at ``dest`` seeded with the shipped library, and the task a timed start selects.

    :param dest: the store's directory (created).
    :raises AdapterError: the shipped library is missing or unreadable.
    :return: ``(dest, task)``: the library's first task.
    """
    from adapters_store import Store
    from policylib.library import LIBRARY_DIR, read_listing
    from policylib.library.seed import seed_store

    seed_store(Store(dest), LIBRARY_DIR)
    return Path(dest), next(iter(read_listing(LIBRARY_DIR)["tasks"]))


def _proc_figures(pid: int) -> tuple[float | None, bool | None]:
    """``(RSS in MiB, whether any of torch's files is mapped)`` of a running process; ``None`` without ``/proc``."""
    rss = torch = None
    with contextlib.suppress(OSError, ValueError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) * 1024 / _MIB
    with contextlib.suppress(OSError):
        maps = Path(f"/proc/{pid}/maps").read_text()
        torch = "/torch/" in maps or "libtorch" in maps
    return rss, torch


def _log_tail(path: Path) -> str:
    with contextlib.suppress(OSError):
        return path.read_text(errors="replace").strip()[-2000:]
    return ""


def _first_status(proc: subprocess.Popen, endpoint: str, deadline: float, log_path: Path) -> Any:
    """Poll ``endpoint`` until the server answers ``status``: each probe opens a client-mode
    session (which fails at once while nothing listens) and sends one ``status`` query.

    :raises PolicylibError: the server exited first.
    :raises ServiceTimeout: no answer before ``deadline`` (``time.perf_counter()``).
    """
    from policylib.serve import zconfig
    from policylib.serve.client import PolicyClient

    while True:
        if proc.poll() is not None:
            raise PolicylibError(f"`serve` exited with code {proc.returncode} before answering: {_log_tail(log_path)}")
        with contextlib.suppress(NotReachable, ServiceTimeout):
            conf = zconfig.client_config([endpoint], mode="client")
            with PolicyClient(config=conf, timeout=STATUS_TIMEOUT_S) as client:
                return client.status()
        if time.perf_counter() >= deadline:
            raise ServiceTimeout(f"`serve` did not answer on {endpoint} in time: {_log_tail(log_path)}")
        time.sleep(POLL_S)


def startup(python: Path, store: Path, task: str, workdir: Path, timeout: float = START_TIMEOUT_S) -> dict[str, Any]:
    """One timed start of ``python -m policylib serve`` until its first ``status`` answer, then a stop.

    :param python: the interpreter of the environment to start the server from.
    :param store: the store to serve (seeded; see :func:`seeded_store`).
    :param task: the task the server selects before it opens its session.
    :param workdir: the server's working directory (not a checkout) and where its log goes.
    :param timeout: seconds to wait for the first answer.
    :raises PolicylibError: the server exited before answering.
    :raises ServiceTimeout: it did not answer within ``timeout``.
    :return: ``seconds`` (start to first answer), ``rss_mib`` and ``torch_loaded`` (the server
        process at that moment; ``None`` without ``/proc``) and ``active_task``.
    """
    from policylib.serve import zconfig

    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    cmd = [str(python), "-m", "policylib", "serve", "--store", str(store), "--listen", endpoint, "--task", task]
    log_path = Path(workdir) / "serve.log"
    with open(log_path, "wb") as out:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=workdir, env=clean_env(), stdout=out, stderr=subprocess.STDOUT)
    try:
        status = _first_status(proc, endpoint, t0 + timeout, log_path)
        seconds = time.perf_counter() - t0
        rss, torch = _proc_figures(proc.pid)
    finally:
        stop_processes([proc])
    return {"seconds": seconds, "rss_mib": rss, "torch_loaded": torch, "active_task": status.active_task}


def measure_startups(
    envs: dict[str, Venv],
    template: Path,
    task: str,
    workdir: Path,
    repeat: int,
    warmup: int = WARMUP,
    on_start: Callable[[], None] | None = None,
) -> dict[str, list[dict[str, Any]]]:
    """``warmup`` untimed, then ``repeat`` timed starts of each environment's ``serve``, interleaved
    (the order of the environments alternates from round to round), each on a fresh copy of ``template``.

    :param envs: the environments by name.
    :param template: a seeded store, copied for each start.
    :param task: the task to select at start.
    :param workdir: a scratch directory.
    :param repeat: timed starts per environment.
    :param warmup: untimed starts per environment first.
    :param on_start: called after each start (a progress bar).
    :return: the timed :func:`startup` results by environment name.
    """
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in envs}
    names = list(envs)
    for i in range(warmup + repeat):
        for name in names if i % 2 == 0 else names[::-1]:
            store = Path(workdir) / f"store-{name}-{i}"
            shutil.copytree(template, store)
            try:
                res = startup(envs[name].python, store, task, workdir)
            finally:
                shutil.rmtree(store, ignore_errors=True)
            log.debug("%s start %d: %.3f s", name, i, res["seconds"])
            if i >= warmup:
                runs[name].append(res)
            if on_start is not None:
                on_start()
    return runs


def summarize(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Median and p99 (s) of the start-up times, the median RSS, and whether any start mapped torch."""
    p = percentiles([r["seconds"] for r in runs])
    rss = [r["rss_mib"] for r in runs if r["rss_mib"] is not None]
    loaded = [r["torch_loaded"] for r in runs if r["torch_loaded"] is not None]
    return {
        "p50_s": p["p50"],
        "p99_s": p["p99"],
        "n": p["n"],
        "samples_s": [r["seconds"] for r in runs],
        "rss_mib": percentiles(rss)["p50"] if rss else None,
        "torch_loaded": any(loaded) if loaded else None,
    }


# --------------------------------------------------------------------------- the run


def run_install_bench(
    out_md: Path = BENCH_MD,
    venv: Path | None = None,
    keep: bool = False,
    repeat: int = 5,
    repo: Path | None = None,
    on_start: Callable[[], None] | None = None,
    show: bool = True,
    note: str | None = None,
) -> dict[str, Any]:
    """Make a robot install, measure it against the running environment, print and write the results.

    :param out_md: the markdown file whose ``install`` section is replaced.
    :param venv: the robot environment's directory (created if it has no interpreter, always kept);
        default: a new temporary directory.
    :param keep: keep the temporary robot environment (its path is in the result and the log).
    :param repeat: timed ``serve`` starts per install.
    :param repo: the checkout to install (default: the one this module belongs to).
    :param on_start: called after each ``serve`` start (:data:`WARMUP` + ``repeat`` per install).
    :param show: print the table.
    :param note: the section's remark on the machine (default: :data:`~benchmarks.install_report.DEFAULT_NOTE`).
    :raises ConfigError: ``repeat < 1``.
    :raises PolicylibError: the robot install or a ``serve`` start fails.
    :return: the figures: ``envs`` (per install: :func:`describe` plus ``startup``,
        :func:`summarize`), ``pip_install_s``, ``robot_venv``, ``task``, ``date``, ``machine``.
    """
    if repeat < 1:
        raise ConfigError(f"repeat must be >= 1, not {repeat}")
    info = machine_info()
    repo = Path(repo) if repo is not None else Path(__file__).resolve().parents[1]
    robot_dir = Path(venv) if venv is not None else Path(tempfile.mkdtemp(prefix="policylib-robot-venv-"))
    res: dict[str, Any] = {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": machine_note(info)}
    res["note"] = note or DEFAULT_NOTE
    res.update(machine_info=info, repeat=repeat, warmup=WARMUP, poll_s=POLL_S, robot_venv=str(robot_dir))
    try:
        with tempfile.TemporaryDirectory(prefix="policylib-bench-install-") as tmp:
            work = Path(tmp)
            res["pip_install_s"] = make_robot_venv(robot_dir, repo, work)
            envs = {ROBOT: Venv(robot_dir, venv_python(robot_dir)), FULL: Venv(Path(sys.prefix), Path(sys.executable))}
            res["envs"] = {name: describe(env, work) for name, env in envs.items()}
            template, res["task"] = seeded_store(work / "template")
            runs = measure_startups(envs, template, res["task"], work, repeat, on_start=on_start)
            for name, samples in runs.items():
                res["envs"][name]["startup"] = summarize(samples)
    finally:
        if venv is None and not keep:
            shutil.rmtree(robot_dir, ignore_errors=True)
        else:
            log.info("kept the robot environment %s", robot_dir)
    if show:
        print_install_table(res)
    publish(out_md, "install", res)
    log.info("wrote the install section of %s", out_md)
    return res
