"""tests/forkserver.py, which forks the vcan guest's Python processes from one that imported the
harness once: a forked process gets the client's arguments, working directory, environment and
files, its exit status and signals pass through the client, and a SIGKILL of the client ends it."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

SERVER = Path(__file__).with_name("forkserver.py")
CHILD = '''import os, signal, sys, time
print("argv", sys.argv[1:], "cwd", os.getcwd(), "env", os.environ.get("FORKSERVER_PROBE"), flush=True)
signal.signal(signal.SIGTERM, lambda *_: sys.exit(130))
print("pid", os.getpid(), flush=True)
if "--sleep" in sys.argv:
    time.sleep(60)
sys.exit(int(sys.argv[1]))
'''


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    folder = tmp_path_factory.mktemp("forkserver")
    (folder / "forkprobe.py").write_text(CHILD)
    socket_path, wrapper = folder / "python.sock", folder / "python"
    process = subprocess.Popen([sys.executable, str(SERVER), "serve", str(socket_path), str(wrapper), "json"],
                               cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while not socket_path.exists():
        assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
        time.sleep(0.05)
    yield wrapper, folder
    process.kill()
    process.wait()


def test_a_forked_process_gets_the_arguments_directory_environment_files_and_exit_status(server, tmp_path):
    wrapper, _ = server
    with open(tmp_path / "out.txt", "w") as out:
        done = subprocess.run([str(wrapper), "-m", "forkprobe", "3", "a b"], cwd=tmp_path, stdout=out,
                              env={**os.environ, "FORKSERVER_PROBE": "yes"}, timeout=60)
    assert done.returncode == 3
    text = (tmp_path / "out.txt").read_text()
    assert f"argv ['3', 'a b'] cwd {tmp_path} env yes" in text


def test_signals_pass_to_the_forked_process_and_a_killed_client_takes_it_along(server, tmp_path):
    wrapper, _ = server
    for number, status in ((signal.SIGTERM, 130), (signal.SIGKILL, -signal.SIGKILL)):
        client = subprocess.Popen([str(wrapper), "-m", "forkprobe", "0", "--sleep"], cwd=tmp_path,
                                  stdout=subprocess.PIPE, text=True)
        child = int(next(line for line in client.stdout if line.startswith("pid")).split()[1])
        started = _start_time(child)
        assert child != client.pid and started is not None
        client.send_signal(number)
        assert client.wait(timeout=60) == status
        deadline = time.monotonic() + 10
        while _start_time(child) == started:
            assert time.monotonic() < deadline, "the forked process outlived its client"
            time.sleep(0.05)


def _start_time(pid: int) -> str | None:
    """The start time of process `pid` (/proc/pid/stat's 22nd field), None where it is gone or a
    zombie: what tells the process from a later one given its pid once it was reaped (pid_max is
    32768 here, and a busy suite goes through pids fast)."""
    try:
        state, *fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return None if state == "Z" else fields[18]


def test_anything_but_a_module_runs_the_real_interpreter(server):
    wrapper, _ = server
    done = subprocess.run([str(wrapper), "-c", "import sys; print(sys.executable)"], capture_output=True,
                          text=True, timeout=60)
    assert done.stdout.strip() == sys.executable
