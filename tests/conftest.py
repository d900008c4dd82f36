import sys
from pathlib import Path

import numpy as np
import pytest

from lkfmu.params import paper_parameters, static_parameters

REPO = Path(__file__).parents[1]


@pytest.fixture(params=["paper", "static"])
def params(request):
    return {"paper": paper_parameters, "static": static_parameters}[request.param]()


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


def _missing(message: str):
    """Skip for want of something, except in CI, which installs it: there the test fails."""
    import os

    if os.environ.get("CI") == "true":
        pytest.fail(message + " (CI installs it: see .ci/run)")
    pytest.skip(message)


def require_tool(path_or_name: str, why: str) -> str:
    """The tool's path, or a skip (a failure in CI) where it is missing."""
    import shutil

    return shutil.which(path_or_name) or _missing(f"{path_or_name} not found: {why}")


def require_files(pattern: str, why: str) -> list[str]:
    """The files matching a glob, or a skip (a failure in CI) where there are none."""
    import glob

    return sorted(glob.glob(pattern)) or _missing(f"nothing matches {pattern}: {why}")


@pytest.fixture(scope="session")
def fmi2_fmus(tmp_path_factory):
    """Both FMI 2.0 FMUs, built once per test session (with the C-host shim where gcc is found)."""
    from lkfmu.fmu.build import build_fmus

    return build_fmus(tmp_path_factory.mktemp("fmi2_fmus"), force=True)


@pytest.fixture(scope="session")
def fmi3_fmus(tmp_path_factory):
    """Both FMI 3.0 FMUs (pythonfmu3), built once per test session."""
    from lkfmu.fmu.build import build_fmus

    return build_fmus(tmp_path_factory.mktemp("fmi3_fmus"), force=True, fmi=3)


@pytest.fixture(scope="session")
def aot_build(tmp_path_factory):
    """tests/aot_kernels.py's kernel modules compiled ahead of time, once for the whole run (one
    folder for all pytest-xdist workers): see aot_kernels.built."""
    import os

    import aot_kernels

    base = tmp_path_factory.getbasetemp()
    return aot_kernels.built((base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "aot_kernels")


_VCAN_PARTS = {}  # name -> make(out, fmus, python) -> shell commands (see vcan_part)
# what the guest's fork server imports once (tests/forkserver.py): the modules the node and run
# processes of the parts import (measured with PYTHONPROFILEIMPORTTIME; the FMUs' too, from
# sys.modules after a run)
GUEST_PRELOADED = ("harness.cli", "harness.nodes.ecu", "harness.nodes.plant", "harness.nodes.launcher",
                   "harness.nodes.options", "harness.cosim", "harness.can.loop", "harness.can.faults", "harness.rundir",
                   "harness.recording", "lkfmu.evaluation", "lkfmu.control.mpc.controller", "lkfmu.fmu.build", "lkfmu.fmu.vehicle",
                   "lkfmu.fmu.controller", "lkfmu.offnominal", "lkfmu.protocols", "can.interfaces.socketcan", "can.io",
                   "fmpy.simulation", "fmpy.validation", "lxml.etree", "xml.dom.minidom", "pythonfmu.fmi2slave",
                   "numpy.ma", "cantools")


def vcan_part(name: str):
    """Register a part of the SocketCAN tests: `make(out, fmus, python)` prepares the folder `out`
    on the host and returns the shell commands to run on vcan0 (`fmus`: a folder of the built FMI
    2.0 FMUs; `python`: the interpreter to start, in the guest the fork server's). All parts run
    one after the other in one `vcan_guest`."""
    def register(make):
        _VCAN_PARTS[name] = make
        return make
    return register


VCAN_INTERFACES = ("vcan0", "vcan1", "vcan2")  # vcan0, and a bus each for the node pairs killed at once


def native_vcan() -> bool:
    """Whether this host has usable VCAN_INTERFACES (else the tests boot a guest kernel with them)."""
    import socket
    from pathlib import Path

    if not all(Path(f"/sys/class/net/{name}").exists() for name in VCAN_INTERFACES):
        return False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (AttributeError, OSError):
        return False


def on_vcan(item) -> bool:
    """Whether the test `item` runs on vcan0 (asks for `vcan_guest`)."""
    return "vcan_guest" in getattr(item, "fixturenames", ())


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist reads the groups
def pytest_collection_modifyitems(config, items):
    """With pytest-xdist (pyproject's addopts): a test module a group (its module fixtures run
    once), the tests on vcan0 one group, first: their worker boots the guest at once and waits
    for it while the others run the rest. Without workers (-n 0): the tests on vcan0 last, the
    guest started with the session (_vcan_started) so that it runs beside the others."""
    vcan = [item for item in items if on_vcan(item)]
    rest = [item for item in items if item not in vcan]
    for item in items:
        item.add_marker(pytest.mark.xdist_group("vcan" if item in vcan else item.nodeid.split("::")[0]))
    items[:] = vcan + rest if hasattr(config, "workerinput") else rest + vcan


@pytest.fixture(scope="session", autouse=True)
def _vcan_started(request, tmp_path_factory):
    """Every registered vcan part, started at the session's start where a test will use vcan0 (in
    a pytest-xdist worker: when its first test on vcan0 asks, see pytest_collection_modifyitems),
    so that the guest's minutes pass while the other tests run; stopped at the session's end if
    still running."""
    if hasattr(request.config, "workerinput") or not any(map(on_vcan, request.session.items)):
        yield None
        return
    started = _start_vcan(tmp_path_factory.mktemp("vcan"))
    yield started
    _stop(*started[0])


YIELD_NICENESS = 5  # the tests beside the guest's path: where they share a core with it, it gets 3/4 (CFS)
_yielded = []  # in this process: whether it yields (set once)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item):
    """A process that runs tests not on vcan0 while the session boots the guest yields the CPU to
    the guest's path (nice YIELD_NICENESS, from its first such test on, for itself and the
    processes it starts): the kernels' build on the host, then qemu's emulation, the session's
    longest path (at equal priority 9 of its 10 minutes on 2 cores), where the other tests have
    time to spare. After the test's fixtures: with -n 0 the guest starts in the first test's
    setup (`_vcan_started`), at the priority it had."""
    yield
    if not _yielded:
        if on_vcan(item):
            return
        boots = not native_vcan() and any(map(on_vcan, item.session.items))
        if boots:
            import os

            os.nice(YIELD_NICENESS)
        _yielded.append(boots)


def _stop(*processes) -> None:
    for process in processes:
        if process.poll() is None:
            process.kill()
            process.wait()


@pytest.fixture(scope="session")
def vcan_guest(request, _vcan_started, tmp_path_factory):
    """{part: its folder} once every vcan part ran (see _start_vcan)."""
    import subprocess

    started = _vcan_started or _start_vcan(tmp_path_factory.mktemp("vcan"))
    (process, *build), folders, out = started
    if _vcan_started is None:
        request.addfinalizer(lambda: _stop(process, *build))
    try:
        process.wait(timeout=3600)
    except subprocess.TimeoutExpired:
        _stop(process)
    _stop(*build)  # done long before, unless the guest failed
    assert [p.returncode for p in build] == [0] * len(build), (out / "kernels.out").read_text()[-3000:]
    assert process.returncode == 0, ((out / "vng.out").read_text()[-3000:], (out / "vng.err").read_text()[-3000:])
    return folders


def _start_vcan(out: Path):
    """Start every registered vcan part on vcan0, into folders under `out`, with the FMI 2.0 FMUs
    built into out/fmus: natively where the host has vcan0, else in one virtme-ng guest (Debian's
    kernel under qemu without KVM: a boot costs 30-60 s, so one boot serves all parts). Returns the
    processes (the guest's, then the kernel build's), {part: its folder} and `out`; each part's exit
    status is in FOLDER/part.status and its output in FOLDER/part.out; out/timeline holds when each
    part ended.

    A Python process's imports cost a minute or more in the guest, so the parts' processes are
    forked by one Python that imported them once (tests/forkserver.py: same command lines, files,
    environment, signals and exit statuses). numba would compile for minutes there, and its
    import and cache cost a minute: the host compiles the kernels ahead of time for a generic CPU
    while the guest boots (tests/kernel_cache.py, into out/kernels), having built the FMUs first,
    and the fork server, having imported the other modules, waits for them before it imports
    lkfmu (so the guest boots while the FMUs are built: its parts need them only then). The
    repository's modules are compiled to bytecode before: where PYTHONDONTWRITEBYTECODE is set
    (as on this project's machines) the guest would compile them from source, 20-100 times
    slower than the host (where compiling them is a quarter of their import time)."""
    import compileall
    import os
    import subprocess

    import kernel_cache
    from lkfmu.fmu.build import build_fmus

    require_tool("candump", "records the bus (can-utils)")
    for package in ("lkfmu", "harness", "can_dbc", "tests"):
        compileall.compile_dir(REPO / package, quiet=1)
    fmus = out / "fmus"
    folders = {name: out / name for name in _VCAN_PARTS}
    lines = ["set -u", f"mark() {{ echo \"$(date +%s.%N) $1\" >> {out}/timeline; }}", "mark booted"]
    guest = not native_vcan()
    python = sys.executable
    build = []
    if not guest:
        build_fmus(fmus, force=True)
    else:
        vng = require_tool("vng", "boots a guest kernel with vcan (pip install virtme-ng)")
        require_tool("qemu-system-x86_64", "runs the guest (apt qemu-system-x86)")
        kernels = require_files("/boot/vmlinuz-*", "the guest's kernel (apt linux-image-amd64)")
        cache = out / "kernels"
        cache.mkdir()
        guest_env = {**kernel_cache.ENV, "LKFMU_CACHE_DIR": str(cache)}  # the kernels the host builds for it
        path = os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])  # the guest's copy
        with open(out / "kernels.out", "w") as log:
            build.append(subprocess.Popen([sys.executable, str(REPO / "tests" / "kernel_cache.py"), "build", str(cache),
                                           str(fmus)], env={**os.environ, **kernel_cache.ENV, "PYTHONPATH": path},
                                          cwd=out, stdout=log, stderr=subprocess.STDOUT))
        python = str(out / "python")
        lines += ["modprobe vcan", *(f"ip link add dev {name} type vcan && ip link set up {name}" for name in VCAN_INTERFACES),
                  *(f"export {name}={value}" for name, value in guest_env.items()),
                  "SOCKETS=$(mktemp -d -p /run 2>/dev/null || mktemp -d)",
                  f"(cd {REPO} && exec {sys.executable} {REPO}/tests/forkserver.py serve $SOCKETS/python.sock "
                  f"{python} --kernels {cache} {' '.join(GUEST_PRELOADED)}) > {out}/forkserver.out 2>&1 &",
                  "SERVER=$!",
                  "until [ -S $SOCKETS/python.sock ]; do kill -0 $SERVER || exit 3; sleep 0.2; done",
                  "mark 'fork server ready'"]
    for name, make in _VCAN_PARTS.items():
        folders[name].mkdir()
        (folders[name] / "part.sh").write_text(make(folders[name], fmus, python))
        lines.append(f"sh {folders[name]}/part.sh > {folders[name]}/part.out 2>&1; "
                     f"echo $? > {folders[name]}/part.status; mark '{name} done'")
    if guest:
        lines.append("kill $SERVER")
    (out / "run.sh").write_text("\n".join(lines) + "\n")
    command = ([vng, "--disable-kvm", "-r", kernels[-1], "--user", "root", "--rwdir", str(out),
                "--exec", f"sh {out / 'run.sh'}"] if guest else ["sh", str(out / "run.sh")])
    with open(out / "vng.out", "w") as stdout, open(out / "vng.err", "w") as stderr:
        process = subprocess.Popen(command, stdout=stdout, stderr=stderr, cwd=REPO)
    return [process, *build], folders, out


def vcan_part_folder(folders: dict, name: str):
    """The folder of a vcan part that ran to exit status 0 (else the failure with its output)."""
    folder = folders[name]
    status = (folder / "part.status").read_text().strip() if (folder / "part.status").exists() else "missing"
    assert status == "0", (f"vcan part {name}: exit status {status}", (folder / "part.out").read_text()[-3000:])
    return folder

