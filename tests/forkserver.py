"""One Python that has imported the harness, forking a process for every `python -m MODULE ...`
of the vcan guest's scripts (tests/conftest.py's vcan_guest).

Under emulation (qemu without KVM) a Python process spends a minute importing numpy, python-can,
cantools, fmpy and the harness before its first step; the guest's scripts start about a dozen.
Here the imports are paid once: `serve` imports the modules named, then forks a child for each
request, which takes the client's stdin, stdout, stderr (passed over the socket), working
directory, environment and arguments and runs the module as `python -m` does, to the same
interpreter exit. The client, `python -I -S forkserver.py SOCKET -m MODULE ARGS` (cheap: no site
packages), stands for the process: it passes the signals it gets on to the child, a SIGKILL of
the client kills the child (its supervisor sees the socket close), and it exits with the child's
status (a signal's death as that signal). The children's `sys.executable` is a wrapper that runs
the client, so the processes a node starts (`run --nodes`: the ECU and the plant) are forked too;
an invocation other than `-m MODULE` runs the real interpreter.
"""

import gc
import json
import os
import select
import signal
import socket
import sys
from pathlib import Path

FORWARDED = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2)
_MESSAGE = 1 << 20  # bytes: a request (arguments and environment) fits


def write_wrapper(path: str, socket_path: str) -> None:
    """An executable that stands for `python`: the client on this server."""
    with open(path, "w") as script:
        script.write(f'#!/bin/sh\nexec {sys.executable} -I -S {os.path.abspath(__file__)} {socket_path} "$@"\n')
    os.chmod(path, 0o755)


def serve(socket_path: str, wrapper: str, modules: list[str], kernels: str | None = None) -> None:
    """Import `modules` (with `kernels`, lkfmu's and the harness's once the kernels the host
    compiles into that folder are there: tests/kernel_cache.py), then serve requests until killed
    (a forked child returns from here to run its module and exit)."""
    import importlib
    import importlib.util
    import time

    def ours(name: str) -> bool:
        return name.split(".")[0] in ("lkfmu", "harness")

    start = time.perf_counter()
    for name in (name for name in modules if not ours(name)):
        importlib.import_module(name)
    print(f"forkserver: imported the others' modules in {time.perf_counter() - start:.1f} s", flush=True)
    if kernels:  # before lkfmu: its kernels take the module compiled ahead of time as they are defined
        spec = importlib.util.spec_from_file_location("kernel_cache", os.path.join(os.path.dirname(__file__),
                                                                                   "kernel_cache.py"))
        kernel_cache = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(kernel_cache)
        start = time.perf_counter()
        said = kernel_cache.wait(Path(kernels))
        print(f"forkserver: {said}, waited {time.perf_counter() - start:.1f} s for them", flush=True)
    start = time.perf_counter()
    for name in filter(ours, modules):
        importlib.import_module(name)
    print(f"forkserver: imported lkfmu's in {time.perf_counter() - start:.1f} s", flush=True)
    gc.collect()
    gc.freeze()  # the children's collector leaves the imported objects alone: their pages stay shared
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    listener.bind(socket_path + ".new")
    listener.listen(16)
    os.rename(socket_path + ".new", socket_path)  # clients wait for the name: it appears ready
    sys.stdout.flush()
    sys.stderr.flush()
    while True:
        while True:  # reap the supervisors that ended
            try:
                if os.waitpid(-1, os.WNOHANG)[0] == 0:
                    break
            except ChildProcessError:
                break
        if not select.select([listener], [], [], 1.0)[0]:
            continue
        connection, _ = listener.accept()
        if os.fork() == 0:
            listener.close()
            _supervise(connection, wrapper)  # returns in the forked child that runs the module
            return
        connection.close()


def _supervise(connection: socket.socket, wrapper: str) -> None:
    """Fork the requested process, tell the client its pid and, once it ended, its status; kill
    it if the client goes away first."""
    data, fds, _, _ = socket.recv_fds(connection, _MESSAGE, 3)
    request = json.loads(data)
    child = os.fork()
    if child == 0:
        connection.close()
        _become(request, fds, wrapper)
        return
    for fd in fds:
        os.close(fd)
    connection.sendall(json.dumps({"pid": child}).encode())
    _log(f"{child} forked: {' '.join(request['argv'][:3])}")
    while True:
        readable = select.select([connection], [], [], 0.05)[0]
        pid, status = os.waitpid(child, os.WNOHANG)
        if pid:
            code = os.waitstatus_to_exitcode(status)
            _log(f"{child} ended: {code}")
            try:
                connection.sendall(json.dumps({"status": code}).encode())
            except OSError:
                pass
            os._exit(0)
        if readable and not connection.recv(_MESSAGE):  # the client died (SIGKILL): so does the child
            os.kill(child, signal.SIGKILL)
            os.waitpid(child, 0)
            os._exit(0)


def _log(line: str) -> None:
    """A line on the server's output, with the time: when each process was forked and ended."""
    import time

    os.write(1, f"forkserver: {time.time():.3f} {line}\n".encode())


def _become(request: dict, fds: list[int], wrapper: str) -> None:
    """In the forked child: the client's files, directory, environment, signal dispositions and
    arguments (then the caller's return runs the module as `python -m` does)."""
    for target, fd in enumerate(fds):
        os.dup2(fd, target)
        os.close(fd)
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    for number in FORWARDED + (signal.SIGCHLD,):
        signal.signal(number, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN if request["sigint_ignored"] else signal.default_int_handler)
    sys.executable = wrapper
    sys.argv = ["-m", *request["argv"]]


def run_module() -> None:
    """In the forked child, after `serve` returned: `python -m MODULE ARGS`."""
    import runpy

    module = sys.argv[1]
    sys.argv = [module, *sys.argv[2:]]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


def client(socket_path: str, argv: list[str]) -> None:
    """Stand for `python ARGV` as a process forked by the server (the real interpreter where
    ARGV is not `-m MODULE ...`)."""
    if len(argv) < 2 or argv[0] != "-m":
        os.execv(sys.executable, [sys.executable, *argv])
    sigint_ignored = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    connection = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    connection.connect(socket_path)
    request = {"argv": argv[1:], "cwd": os.getcwd(), "env": dict(os.environ), "sigint_ignored": sigint_ignored}
    state = {"pid": None, "pending": []}

    def forward(number, _frame):
        if state["pid"] is None:
            state["pending"].append(number)
        else:
            os.kill(state["pid"], number)

    for number in FORWARDED:
        if not (number == signal.SIGINT and sigint_ignored):
            signal.signal(number, forward)
    socket.send_fds(connection, [json.dumps(request).encode()], [0, 1, 2])
    while True:
        data = connection.recv(_MESSAGE)
        if not data:
            sys.exit("forkserver: the server went away")
        reply = json.loads(data)
        if "pid" in reply:
            state["pid"] = reply["pid"]
            for number in state["pending"]:
                os.kill(state["pid"], number)
            continue
        code = reply["status"]
        if code >= 0:
            os._exit(code)
        signal.signal(-code, signal.SIG_DFL)
        os.kill(os.getpid(), -code)
        os._exit(128 - code)


if __name__ == "__main__":
    if sys.argv[1] == "serve":  # serve SOCKET WRAPPER [--kernels DIR] MODULE... (from the folder `python -m` runs in)
        sys.path[0] = os.getcwd()
        write_wrapper(sys.argv[3], sys.argv[2])
        kernels = sys.argv[5] if sys.argv[4:5] == ["--kernels"] else None
        serve(sys.argv[2], sys.argv[3], sys.argv[6:] if kernels else sys.argv[4:], kernels)
        run_module()
    else:  # SOCKET ARGS...
        client(sys.argv[1], sys.argv[2:])
