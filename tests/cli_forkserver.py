"""A fork server for ``trajcast`` runs: one interpreter that has imported the heavy third-party
libraries once, forking a child per command that then runs as ``python -m trajcast.cli ARGS`` would.

Started by tests/conftest.py (:class:`ForkServer` there) as ``python -c SOURCE REQUEST_FD REPLY_FD``.
A fresh interpreter spends most of a run that ends at argument or input checking importing torch,
numba and scipy (2 to 5 s on a busy 2-core machine); a child forked from here starts with them
imported, and is otherwise a new process as a user starts one: its own pid, its own file
descriptors 0, 1, 2 (``/dev/null``, then a file each for stdout and stderr, nothing else of the
server's), its working directory, its environment, ``sys.argv`` and ``sys.path[0]`` as ``-m`` sets
them, the project's modules imported by the command itself (only ``trajcast.cli``, which ``-m
trajcast.cli`` imports first anyway, is imported here), and the interpreter's own ending of the run:
``SystemExit``, an uncaught exception (traceback on stderr, exit code 1), ``atexit`` handlers,
non-daemon threads.

Protocol, one JSON object a line: a request on REQUEST_FD (argv, cwd, env, stdout, stderr: file
paths), then two replies on REPLY_FD: ``{"pid": N}`` once the child runs, ``{"returncode": N}`` once
it has ended (negative: killed by that signal). One request at a time; EOF ends the server. What the
server itself prints (its stdout and stderr: a file) must be nothing; the caller checks.
"""

from __future__ import annotations

import gc
import json
import os
import runpy
import sys
from typing import Any

PRELOAD = ("numpy", "scipy.ndimage", "scipy.optimize", "scipy.stats", "numba", "torch", "safetensors.torch", "fastapi", "pydantic_settings")


def _read_line(fd: int) -> bytes:
    """One line from fd, byte by byte (nothing read beyond it: the next request stays in the pipe)."""
    out = bytearray()
    while (byte := os.read(fd, 1)) and byte != b"\n":
        out += byte
    return bytes(out)


def _become(request: dict[str, Any], protocol: tuple[int, int]) -> None:
    """In the child: the file descriptors, working directory, environment and argv of the run."""
    for fd in protocol:
        os.close(fd)
    for fd, path, flags in (
        (0, os.devnull, os.O_RDONLY),
        (1, request["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC),
        (2, request["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC),
    ):
        opened = os.open(path, flags)
        os.dup2(opened, fd)
        os.close(opened)
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    sys.argv = ["-m", *request["argv"]]  # run_module puts the module's path in argv[0], as -m does
    sys.path[0] = os.getcwd()  # -m: the working directory first


def serve(requests: int, replies: int) -> dict[str, Any] | None:
    """Answer requests until EOF; in a child, return its request instead."""
    import trajcast.cli  # noqa: F401  (the first import of `python -m trajcast.cli`)

    for name in PRELOAD:
        __import__(name)

    def reply(message: dict[str, Any]) -> None:
        os.write(replies, json.dumps(message).encode() + b"\n")

    gc.freeze()  # what is imported now stays where it is: the children's collections, at exit too, pass it over
    reply({"ready": True})
    while line := _read_line(requests):
        request = json.loads(line)
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            _become(request, (requests, replies))
            return request
        reply({"pid": pid})
        _, status = os.waitpid(pid, 0)
        reply({"returncode": os.waitstatus_to_exitcode(status)})
    return None


if __name__ == "__main__" and serve(int(sys.argv[1]), int(sys.argv[2])) is not None:
    # the child: the command at the top level, so that the interpreter ends it as it ends `python -m`
    runpy.run_module("trajcast.cli", run_name="__main__", alter_sys=True)
