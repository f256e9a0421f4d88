#!/usr/bin/env python3
"""Run a command inside User-Mode Linux with a real SocketCAN vcan0 up (the integration harness).

    python tools/vcan.py [--timeout S] [--mem SIZE] [--env K=V ...] -- CMD [ARG ...]

The host kernel has no CAN; User-Mode Linux (Debian `user-mode-linux`) boots in a few seconds on
the host's root filesystem (hostfs, writes go through) with the vcan and can-raw modules. The
command runs inside with the caller's working directory and environment (PATH with the venv),
its stdout and stderr stream back to the host's, and its exit status becomes this script's
(UML's own exit status is not the command's: the job writes it to a file that is read back).
Exit 124 on timeout; 125 when the harness itself cannot run (with the reason on stderr).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import platform
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

UML = "linux.uml"
MODULES = Path("/usr/lib/uml/modules")
HARNESS_FAILED = 125
TIMED_OUT = 124
# Host variables that must not leak into the job (they describe the host's own run).
_DROP_ENV = {"PYTEST_CURRENT_TEST", "PYTEST_XDIST_WORKER", "TMPDIR"}

# With the seccomp filter below the guest's context switches keep only the SSE register state, so
# nothing inside may use AVX: glibc, numpy and OpenBLAS are told to stay on SSE code paths.
_NO_AVX = {
    "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX,-AVX2,-AVX512F,-AVX512VL,-AVX512BW,-AVX512DQ,-AVX512CD,-FMA,"
    "-AVX_Fast_Unaligned_Load",
    "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4",
    "OPENBLAS_CORETYPE": "NEHALEM",
    "OPENBLAS_NUM_THREADS": "1",
}

_INIT = """#!/bin/sh
export PATH=/usr/sbin:/usr/bin:/sbin:/bin HOME=/root LANG=C.UTF-8
{no_avx}
mount -t proc proc /proc; mount -t sysfs sys /sys; mount -t tmpfs tmp /run
mount -t tmpfs tmp /dev/shm
K=$(uname -r); mkdir -p /lib/modules/$K
mount --bind /usr/lib/uml/modules/$K /lib/modules/$K
modprobe vcan && modprobe can-raw && modprobe can-bcm
ip link add dev vcan0 type vcan && ip link set vcan0 txqueuelen 1000 && ip link set up vcan0
ip link set lo up
sh {job} >{out} 2>{err} </dev/null; echo "JOB_RC=$?" >{rc}.tmp; mv {rc}.tmp {rc}
echo "JOB_RC=$(cat {rc})"
poweroff -f
"""


def _prepare_uml() -> None:
    """preexec_fn for UML: the seccomp filter below, and a raised scheduling priority.

    Everything inside UML (drives, master, candump, the guest kernel) shares one host thread of
    CPU; when other jobs load the host, the guest's CANopen timing falls apart. Root may raise the
    priority (nice -10); others keep the default.
    """
    with contextlib.suppress(PermissionError):
        os.nice(-10)
    _no_xstate_ptrace()


def _no_xstate_ptrace() -> None:
    """preexec_fn for UML: make ptrace(PTRACE_GETREGSET, pid, NT_X86_XSTATE) fail with EIO.

    UML 6.1 saves and restores its processes' FPU state with an XSAVE buffer of fixed size, which
    a host kernel with AMX refuses (EFAULT: "ptrace set fp regs failed, errno = 14", then init
    dies). When the XSTATE regset probe fails, UML falls back to the plain FXSAVE regset that any
    x86-64 host accepts. A seccomp filter (no privileges needed) does exactly that and nothing else.
    """
    ld_abs, jeq, ret = 0x20, 0x15, 0x06  # BPF_LD|W|ABS, BPF_JMP|JEQ|K, BPF_RET|K
    prog = [
        (ld_abs, 0, 0, 4),
        (jeq, 0, 7, 0xC000003E),  # seccomp_data.arch == AUDIT_ARCH_X86_64
        (ld_abs, 0, 0, 0),
        (jeq, 0, 5, 101),  # nr == ptrace
        (ld_abs, 0, 0, 16),
        (jeq, 0, 3, 0x4204),  # args[0] == PTRACE_GETREGSET
        (ld_abs, 0, 0, 32),
        (jeq, 0, 1, 0x202),  # args[2] == NT_X86_XSTATE
        (ret, 0, 0, 0x00050000 | 5),  # SECCOMP_RET_ERRNO | EIO
        (ret, 0, 0, 0x7FFF0000),  # SECCOMP_RET_ALLOW
    ]
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *i) for i in prog))

    class SockFprog(ctypes.Structure):
        _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]

    fprog = SockFprog(len(prog), ctypes.addressof(code))
    libc = ctypes.CDLL(None, use_errno=True)
    pr_set_no_new_privs, pr_set_seccomp, seccomp_mode_filter = 38, 22, 2
    if libc.prctl(pr_set_no_new_privs, 1, 0, 0, 0) or libc.prctl(
        pr_set_seccomp, seccomp_mode_filter, ctypes.byref(fprog), 0, 0
    ):
        raise OSError(ctypes.get_errno(), "cannot install the seccomp filter for UML")


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


def _memory_dir(mem: str) -> str | None:
    """/dev/shm if it has room for UML's memory (`mem`, e.g. "1G") and a margin, else TMPDIR's default."""
    units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
    need = int(mem[:-1]) * units[mem[-1].upper()] if mem[-1:].upper() in units else int(mem)
    try:
        st = os.statvfs("/dev/shm")
    except OSError:
        return None
    return "/dev/shm" if st.f_bavail * st.f_frsize > 2 * need else None


def unavailable_reason() -> str | None:
    """Why the harness cannot run on this machine, or None if it can (not booting it)."""
    if platform.system() != "Linux":
        return "User-Mode Linux needs a Linux host"
    if shutil.which(UML) is None:
        return f"{UML} not found (Debian package user-mode-linux)"
    if not MODULES.is_dir() or not any(MODULES.iterdir()):
        return f"no UML kernel modules in {MODULES}"
    for tool in ("ip", "modprobe"):
        if shutil.which(tool) is None and not Path(f"/usr/sbin/{tool}").exists():
            return f"{tool} not found (packages iproute2, kmod)"
    return None


def _job_script(cmd: list[str], cwd: Path, env: dict[str, str]) -> str:
    lines = ["#!/bin/sh"]
    lines += [f"export {k}={shlex.quote(v)}" for k, v in env.items() if k.isidentifier()]
    lines += [f"cd {shlex.quote(str(cwd))} || exit 126", "exec " + shlex.join(cmd)]
    return "\n".join(lines) + "\n"


class _Tail(threading.Thread):
    """Copies what the job appends to a file onto a host stream while UML runs."""

    def __init__(self, path: Path, sink) -> None:
        super().__init__(daemon=True)
        self.path, self.sink, self.done = path, sink, threading.Event()
        self.chunks: list[str] = []

    def run(self) -> None:
        pos = 0
        while True:
            finished = self.done.is_set()
            if self.path.exists():
                with self.path.open("rb") as f:
                    f.seek(pos)
                    data = f.read()
                pos += len(data)
                if data:
                    text = data.decode("utf-8", "replace")
                    self.chunks.append(text)
                    if self.sink is not None:
                        self.sink.write(text)
                        self.sink.flush()
            if finished:
                return
            self.done.wait(0.2)

    @property
    def text(self) -> str:
        return "".join(self.chunks)


def run(
    cmd: list[str],
    cwd: str | Path | None = None,
    env: dict[str, str] | None = None,
    timeout: float = 900.0,
    mem: str = "1G",
    stream: bool = False,
) -> Result:
    """Boot UML, run `cmd` inside with vcan0 up, and return its exit status and output.

    env: the job's environment (default: this process's, so PATH keeps the venv); the job also
    gets CELLGATE_IN_UML=1. stream: copy the output live to this process's stdout/stderr.
    """
    reason = unavailable_reason()
    if reason is not None:
        return Result(HARNESS_FAILED, "", f"vcan harness: {reason}\n")
    job_env = {k: v for k, v in (os.environ if env is None else env).items() if k not in _DROP_ENV}
    job_env |= {"CELLGATE_IN_UML": "1", **_NO_AVX}
    with contextlib.ExitStack() as stack:
        tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="cellgate-vcan-"))
        d = Path(tmp)
        files = {name: d / name for name in ("job.sh", "init.sh", "out", "err", "rc")}
        files["job.sh"].write_text(_job_script(cmd, Path(cwd or os.getcwd()).resolve(), job_env))
        files["init.sh"].write_text(
            _INIT.format(
                job=files["job.sh"],
                out=files["out"],
                err=files["err"],
                rc=files["rc"],
                no_avx="export " + " ".join(f"{k}={shlex.quote(v)}" for k, v in _NO_AVX.items()),
            )
        )
        files["init.sh"].chmod(0o755)
        boot = [
            shutil.which(UML),
            "quiet",
            f"mem={mem}",
            "root=/dev/root",
            "rootfstype=hostfs",
            "rootflags=/",
            "rw",
            f"init={files['init.sh']}",
            "con0=fd:0,fd:1",
            "con=null",
        ]
        tails = [
            _Tail(files["out"], sys.stdout if stream else None),
            _Tail(files["err"], sys.stderr if stream else None),
        ]
        for t in tails:
            t.start()
        # UML keeps its guest memory in a file under TMPDIR: our private directory, in tmpfs where
        # there is one, so the guest's RAM stays in the host's RAM and never waits on the disk. It
        # was not the cause of UML's stalls here (264-392 ms at rest, the same with the file on disk
        # or in /dev/shm): this machine's DAMON "pageout" scheme takes only unmapped page cache.
        mem_dir = stack.enter_context(
            tempfile.TemporaryDirectory(prefix="cellgate-uml-", dir=_memory_dir(mem))
        )
        uml_env = {**os.environ, "TMPDIR": mem_dir}
        proc = subprocess.Popen(
            boot,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=uml_env,
            start_new_session=True,
            preexec_fn=_prepare_uml,
        )
        try:
            console, _ = proc.communicate(timeout=timeout)
            timed_out = False
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            console, _ = proc.communicate()
            timed_out = True
        for t in tails:
            t.done.set()
            t.join()
        out, err = tails[0].text, tails[1].text
        if timed_out:
            return Result(TIMED_OUT, out, err + f"vcan harness: timed out after {timeout:.0f} s\n")
        rc_text = files["rc"].read_text().strip() if files["rc"].exists() else ""
        if not rc_text.startswith("JOB_RC="):
            tail = console.decode("utf-8", "replace").strip().splitlines()[-15:]
            return Result(
                HARNESS_FAILED,
                out,
                err + "vcan harness: UML ended without the job's status; console:\n" + "\n".join(tail) + "\n",
            )
        return Result(int(rc_text.split("=", 1)[1]), out, err)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="tools/vcan.py",
        description="Run CMD inside User-Mode Linux with vcan0 up; exit with CMD's status.",
    )
    parser.add_argument(
        "--timeout", type=float, default=900.0, help="seconds before UML is killed (exit 124)"
    )
    parser.add_argument("--mem", default="1G", help="UML memory (default 1G)")
    parser.add_argument("--env", action="append", default=[], metavar="K=V", help="extra variable for CMD")
    parser.add_argument("--check", action="store_true", help="only say whether the harness can run here")
    parser.add_argument("cmd", nargs=argparse.REMAINDER, help="-- CMD [ARG ...]")
    args = parser.parse_args(argv)
    reason = unavailable_reason()
    if args.check:
        print(reason or "ok")
        return HARNESS_FAILED if reason else 0
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not cmd:
        parser.error("no command given (tools/vcan.py -- CMD ...)")
    env = dict(os.environ)
    for item in args.env:
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            parser.error(f"--env takes K=V, not {item!r}")
        env[key] = value
    started = time.monotonic()
    result = run(cmd, env=env, timeout=args.timeout, mem=args.mem, stream=True)
    if result.returncode in (HARNESS_FAILED, TIMED_OUT) and "vcan harness:" in result.stderr:
        sys.stderr.write(result.stderr.splitlines()[-1] + "\n")
    print(f"vcan harness: exit {result.returncode} after {time.monotonic() - started:.1f} s", file=sys.stderr)
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
