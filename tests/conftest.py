import numpy as np
import pytest

from lkfmu.params import paper_parameters, static_parameters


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


_VCAN_PARTS = {}  # name -> make(out, fmus) -> shell commands (see vcan_part)


def vcan_part(name: str):
    """Register a part of the SocketCAN tests: `make(out, fmus)` prepares the folder `out` on the
    host and returns the shell commands to run on vcan0 (`fmus`: a folder of the built FMI 2.0
    FMUs). All parts run one after the other in one `vcan_guest`."""
    def register(make):
        _VCAN_PARTS[name] = make
        return make
    return register


def native_vcan() -> bool:
    """Whether this host has a usable vcan0 (else the tests boot a guest kernel with one)."""
    import socket
    from pathlib import Path

    if not Path("/sys/class/net/vcan0").exists():
        return False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (AttributeError, OSError):
        return False


@pytest.fixture(scope="session")
def vcan_guest(tmp_path_factory, fmi2_fmus):
    """Every registered vcan part, run once on vcan0: natively where the host has it, else in one
    virtme-ng guest (Debian's kernel under qemu without KVM: a boot costs 30-60 s, so one boot
    serves all parts). Returns {part: its folder}; each part's exit status is in FOLDER/part.status
    and its output in FOLDER/part.out. In the guest numba is hidden: it would compile for minutes
    under emulation, and even disabled its import costs ~18 s a process there (lkfmu/_jit.py runs
    the kernels as plain Python without it)."""
    import subprocess
    from pathlib import Path

    require_tool("candump", "records the bus (can-utils)")
    out = tmp_path_factory.mktemp("vcan")
    fmus = Path(fmi2_fmus["LaneKeepingController"]).parent
    folders = {name: out / name for name in _VCAN_PARTS}
    lines = ["set -u"]
    guest = not native_vcan()
    if guest:
        vng = require_tool("vng", "boots a guest kernel with vcan (pip install virtme-ng)")
        require_tool("qemu-system-x86_64", "runs the guest (apt qemu-system-x86)")
        kernels = require_files("/boot/vmlinuz-*", "the guest's kernel (apt linux-image-amd64)")
        hidden = out / "without_numba" / "numba"
        hidden.mkdir(parents=True)
        (hidden / "__init__.py").write_text('raise ImportError("numba is hidden in the guest")\n')
        lines += ["modprobe vcan", "ip link add dev vcan0 type vcan", "ip link set up vcan0",
                  f"export PYTHONPATH={hidden.parent}${{PYTHONPATH:+:$PYTHONPATH}}"]
    for name, make in _VCAN_PARTS.items():
        folders[name].mkdir()
        (folders[name] / "part.sh").write_text(make(folders[name], fmus))
        lines.append(f"sh {folders[name]}/part.sh > {folders[name]}/part.out 2>&1; "
                     f"echo $? > {folders[name]}/part.status")
    (out / "run.sh").write_text("\n".join(lines) + "\n")
    command = ([vng, "--disable-kvm", "-r", kernels[-1], "--user", "root", "--rwdir", str(out),
                "--exec", f"sh {out / 'run.sh'}"] if guest else ["sh", str(out / "run.sh")])
    done = subprocess.run(command, capture_output=True, text=True, timeout=3600, cwd=Path(__file__).parents[1])
    assert done.returncode == 0, (done.stdout[-3000:], done.stderr[-3000:])
    return folders


def vcan_part_folder(folders: dict, name: str):
    """The folder of a vcan part that ran to exit status 0 (else the failure with its output)."""
    folder = folders[name]
    status = (folder / "part.status").read_text().strip() if (folder / "part.status").exists() else "missing"
    assert status == "0", (f"vcan part {name}: exit status {status}", (folder / "part.out").read_text()[-3000:])
    return folder

