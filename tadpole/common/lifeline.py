"""Start a child that dies with its parent, with no Python of the parent between fork and exec.

A parent that holds gRPC channels (threads, epoll descriptors) must not run Python code in a
forked child (`preexec_fn`): it can deadlock or crash there. Instead the child is started as

    python -m tadpole.common.lifeline PARENT_PID PROGRAM [ARG ...]

which is a fresh interpreter: it asks Linux to send it SIGTERM when its parent dies
(`prctl(PR_SET_PDEATHSIG)`, which survives `exec`), checks that the parent is still the one
that started it (it may have died before the prctl), and then `exec`s PROGRAM in place, so the
child's pid, stdio and process group are the ones the parent set up. Elsewhere than Linux it
only execs (no parent-death signal there).

Linux sends the signal when the *thread* that forked the child exits: start children from a
thread that lives as long as they should (the runner uses its main thread).
"""

from __future__ import annotations

import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def wrap(argv: list[str], parent_pid: int | None = None) -> list[str]:
    """The argv that runs `argv` as a child of this process that gets SIGTERM when it dies."""
    if not argv:
        raise ValueError("wrap needs a program to run")
    pid = os.getpid() if parent_pid is None else parent_pid
    return [sys.executable, "-m", "tadpole.common.lifeline", str(pid), *argv]


def _set_parent_death_signal(sig: int) -> None:
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0) != 0:
        errno = ctypes.get_errno()
        raise OSError(errno, f"prctl(PR_SET_PDEATHSIG) failed: {os.strerror(errno)}")


def main(argv: list[str]) -> int:
    if len(argv) < 2 or not argv[0].isdigit():
        print("usage: python -m tadpole.common.lifeline PARENT_PID PROGRAM [ARG ...]",
              file=sys.stderr)  # fmt: skip
        return 2
    parent, program = int(argv[0]), argv[1:]
    _set_parent_death_signal(signal.SIGTERM)
    if os.getppid() != parent:  # the parent died before the prctl: nobody to live for
        return 1
    try:
        os.execvp(program[0], program)
    except OSError as e:
        print(f"lifeline: cannot run {program[0]}: {e.strerror or e}", file=sys.stderr)
        return 127
    return 0  # not reached: exec replaced this process


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
