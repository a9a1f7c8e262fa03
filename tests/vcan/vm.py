"""Run a command where SocketCAN vcan0..vcan2 exist: natively if this kernel has vcan, else in a VM.

    python tests/vcan/vm.py [--mode auto|native|vm] [--timeout S] [-- CMD ...]

CMD defaults to `.venv/bin/python -m pytest -q tests/vcan`; it runs in the repository root with
RTCONTROL_VCAN=1 (the vcan tests then fail instead of skipping when vcan is missing) and its exit
status is this script's. Native (a lab PC, root): `modprobe vcan`, create and raise vcan0..2 if
missing, run CMD. VM (dev/CI machines have no AF_CAN): install what is missing (qemu, a Debian
kernel, busybox, can-utils, squashfs-tools; virtme-ng into .venv), boot the installed kernel with
virtme-ng (software emulation, no KVM) over the host's filesystem, create the links there, run CMD.
Anything that prevents running CMD exits non-zero with a message naming the cause: never a skip.

Speed (docs/vcan.md): the guest sees the host filesystem over 9p, where every file lookup is a slow
round trip; Python's interpreter and the venv are therefore packed into a squashfs image (built once,
cached, rebuilt when the venv changes) attached as a virtio disk and bind-mounted over their paths
inside the guest. The repository itself stays on 9p (read-only); its modules are byte-compiled on
the host first so the guest does not compile them. Guest output goes to a shared read-write
directory that this script follows live.
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
VENV = REPO / ".venv"
CHANNELS = ("vcan0", "vcan1", "vcan2")
DEFAULT_CMD = [".venv/bin/python", "-m", "pytest", "-q", "--durations=0", "tests/vcan"]
CACHE = Path(os.environ.get("RTCONTROL_VCAN_CACHE", "/var/cache/rtcontrol-vcan"))
APT = {  # tool -> Debian package providing it
    "qemu-system-x86_64": "qemu-system-x86",
    "busybox": "busybox-static",
    "candump": "can-utils",
    "mksquashfs": "squashfs-tools",
}
# Left out of the image: big packages nothing under tests/vcan imports (absent inside the VM, since the
# image is bind-mounted over the venv) and the interpreter's own test suite, headers and static lib.
IMAGE_EXCLUDES = (
    "lib/python3.*/test", "lib/python3.*/site-packages", "lib/python3.*/idlelib", "lib/python3.*/tkinter",
    "lib/python3.*/lib2to3", "lib/python3.*/ensurepip", "lib/python3.*/config-3.*", "include", "share",
)  # fmt: skip
VENV_EXCLUDES = (
    "scipy*",
    "mujoco*",
    "matplotlib",
    "OpenGL",
    "fontTools",
    "networkx",
    "PIL",
    "pillow.libs",
    "pip",
    "ruff",
)


class HarnessError(RuntimeError):
    """The harness cannot provide vcan (no native vcan, and the VM cannot be set up or booted)."""


def log(msg: str) -> None:
    print(f"[vcan] {msg}", file=sys.stderr, flush=True)


# --- native -------------------------------------------------------------------------------------
def native_vcan_reason() -> str | None:
    """None if this kernel can do SocketCAN with vcan (AF_CAN sockets + the vcan driver), else why not."""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        return f"no AF_CAN in this kernel ({exc})"
    if Path("/sys/module/vcan").exists() or all(Path(f"/sys/class/net/{c}").exists() for c in CHANNELS):
        return None
    r = subprocess.run(["modprobe", "vcan"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"modprobe vcan failed: {r.stderr.strip() or r.returncode}"
    return None


def create_links() -> None:
    for ch in CHANNELS:
        if not Path(f"/sys/class/net/{ch}").exists():
            subprocess.run(["ip", "link", "add", "dev", ch, "type", "vcan"], check=True)
        subprocess.run(["ip", "link", "set", "up", ch], check=True)


def run_native(cmd: list[str], timeout: float) -> int:
    try:
        create_links()
    except (subprocess.CalledProcessError, FileNotFoundError) as exc:
        raise HarnessError(f"vcan exists but creating {', '.join(CHANNELS)} failed (root needed): {exc}") from exc
    env = dict(os.environ, RTCONTROL_VCAN="1")
    log(f"native vcan: running {shlex.join(cmd)}")
    try:
        return subprocess.run(cmd, cwd=REPO, env=env, timeout=timeout).returncode
    except subprocess.TimeoutExpired as exc:
        raise HarnessError(f"command timed out after {timeout:.0f} s") from exc


# --- VM prerequisites ---------------------------------------------------------------------------
def kernel_with_vcan() -> tuple[str, str] | None:
    """(vmlinuz path, release) of the newest installed kernel that ships the vcan module."""
    found = []
    for path in glob.glob("/boot/vmlinuz-*"):
        release = path.removeprefix("/boot/vmlinuz-")
        if glob.glob(f"/lib/modules/{release}/kernel/drivers/net/can/vcan.ko*") and os.access(path, os.R_OK):
            found.append((os.path.getmtime(path), path, release))
    return max(found)[1:] if found else None


def _apt_install(packages: list[str]) -> None:
    if os.geteuid() != 0:
        raise HarnessError(f"missing {' '.join(packages)}; install them (apt-get install) or run as root")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    log(f"apt-get install {' '.join(packages)}")
    cmd = ["apt-get", "install", "-y", "-q", "--no-install-recommends", *packages]
    if subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL).returncode != 0:
        subprocess.run(["apt-get", "update", "-q"], env=env, stdout=subprocess.DEVNULL, check=False)
        if subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL).returncode != 0:
            raise HarnessError(f"apt-get install {' '.join(packages)} failed")


def ensure_prerequisites() -> tuple[str, Path]:
    """Install what the VM needs if missing (idempotent); returns (kernel path, vng path)."""
    missing = [pkg for tool, pkg in APT.items() if shutil.which(tool) is None]
    if kernel_with_vcan() is None:
        missing.append("linux-image-amd64")
    if missing:
        _apt_install(missing)
    kernel = kernel_with_vcan()
    if kernel is None:
        raise HarnessError("no /boot/vmlinuz-* with a vcan module in /lib/modules after installing linux-image-amd64")
    vng = VENV / "bin" / "vng"
    if not vng.exists():
        log("pip install virtme-ng into .venv")
        r = subprocess.run([str(VENV / "bin" / "pip"), "install", "-q", "virtme-ng"])
        if r.returncode != 0 or not vng.exists():
            raise HarnessError("pip install virtme-ng failed")
    return kernel[0], vng


# --- the Python image ---------------------------------------------------------------------------
def python_roots() -> tuple[Path, Path]:
    """(base interpreter prefix, venv) the repo's .venv runs on."""
    cfg = (VENV / "pyvenv.cfg").read_text()
    home = next(line.split("=", 1)[1].strip() for line in cfg.splitlines() if line.startswith("home"))
    return Path(home).resolve().parent, VENV.resolve()


def python_image() -> Path | None:
    """A squashfs of the interpreter + venv (None if it cannot be built: the guest then uses 9p)."""
    base, venv = python_roots()
    stamp = [str(base), str(venv)]
    for p in (base / "lib", *venv.glob("lib/python3*/site-packages")):
        stamp.append(f"{p}:{p.stat().st_mtime_ns if p.exists() else 0}")
    key = hashlib.sha256("\n".join(stamp).encode()).hexdigest()[:16]
    image = CACHE / f"python-{key}.sqfs"
    if image.exists():
        return image
    try:
        CACHE.mkdir(parents=True, exist_ok=True)
        for old in CACHE.glob("python-*.sqfs"):
            old.unlink()
    except OSError as exc:
        log(f"cannot use {CACHE} ({exc}); the guest imports over 9p (slower)")
        return None
    excludes = [f"base/{e}" for e in IMAGE_EXCLUDES]
    excludes += [f"venv/lib/python3.*/site-packages/{e}" for e in VENV_EXCLUDES] + ["venv/bin/ruff"]
    with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
        # mksquashfs names top-level entries after the source; links give them fixed names.
        os.symlink(base, Path(tmp) / "base")
        os.symlink(venv, Path(tmp) / "venv")
        t0 = time.monotonic()
        sources = [f"{tmp}/base/", f"{tmp}/venv/"]
        part = image.with_suffix(".part")
        cmd = ["mksquashfs", *sources, str(part), "-noappend", "-no-progress", "-quiet", "-no-xattrs",
               "-noI", "-noD", "-noF", "-noX", "-keep-as-directory", "-wildcards", "-e", *excludes]  # fmt: skip
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            log(f"mksquashfs failed ({r.stderr.strip()[:300]}); the guest imports over 9p (slower)")
            return None
        part.rename(image)
        log(f"built {image} ({image.stat().st_size / 1e6:.0f} MB) in {time.monotonic() - t0:.1f} s")
    return image


# --- the VM -------------------------------------------------------------------------------------
GUEST_SCRIPT = """\
exec >"$OUT/guest.log" 2>&1
echo "guest: up after $(cut -d' ' -f1 /proc/uptime) s"
if [ -n "$PYIMG" ]; then
  mkdir -p /run/pyimg
  if mount -t squashfs -o ro /dev/vda /run/pyimg && mount --bind /run/pyimg/base "$PYBASE" \\
     && mount --bind /run/pyimg/venv "$PYVENV"; then echo "guest: python image mounted"
  else echo "guest: python image NOT mounted, importing over 9p"; fi
fi
modprobe vcan || { echo "guest: modprobe vcan failed"; echo 90 >"$OUT/rc"; exit 90; }
for ch in vcan0 vcan1 vcan2; do
  ip link add dev $ch type vcan && ip link set up $ch || { echo "guest: $ch failed"; echo 91 >"$OUT/rc"; exit 91; }
done
echo "guest: vcan0..2 up after $(cut -d' ' -f1 /proc/uptime) s; running: $CMD"
cd "$REPO"
export RTCONTROL_VCAN=1 PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 HOME=/tmp
export PYTEST_ADDOPTS="-p no:cacheprovider $PYTEST_ADDOPTS"
sh -c "$CMD" >"$OUT/cmd.log" 2>&1
rc=$?
echo "guest: command exited $rc after $(cut -d' ' -f1 /proc/uptime) s"
echo $rc >"$OUT/rc"
"""


def _follow(path: Path, stop: threading.Event, sink) -> None:  # noqa: ANN001
    """Copy a file another machine appends to (the guest, over 9p) to `sink` as it grows."""
    pos = 0
    while True:
        done = stop.is_set()
        if path.exists():
            with path.open("rb") as f:
                f.seek(pos)
                chunk = f.read()
            if chunk:
                pos += len(chunk)
                sink.write(chunk.decode(errors="replace"))
                sink.flush()
        if done:
            return
        stop.wait(0.5)


def run_vm(cmd: list[str], timeout: float, cpus: int, memory: str) -> int:
    kernel, vng = ensure_prerequisites()
    image = python_image()
    subprocess.run([str(VENV / "bin" / "python"), "-m", "compileall", "-q", "drivers", "hil_sim", "rtcontrol", "tests"],
                   cwd=REPO, stdout=subprocess.DEVNULL, check=False)  # fmt: skip
    base, venv = python_roots()
    out = Path(tempfile.mkdtemp(prefix="rtcontrol-vcan-"))
    (out / "guest.sh").write_text(GUEST_SCRIPT)
    env_line = " ".join(
        f"{k}={shlex.quote(v)}"
        for k, v in {
            "OUT": str(out), "REPO": str(REPO), "CMD": shlex.join(cmd), "PYIMG": str(image or ""),
            "PYBASE": str(base), "PYVENV": str(venv), "PYTEST_ADDOPTS": os.environ.get("PYTEST_ADDOPTS", ""),
        }.items()
    )  # fmt: skip
    argv = [str(vng), "--run", kernel, "--disable-kvm", "--cpus", str(cpus), "--memory", memory,
            "--rwdir", str(out), "--cwd", str(REPO)]  # fmt: skip
    if image is not None:
        argv.append(f"--qemu-opts=-drive file={image},format=raw,if=virtio,readonly=on")  # "=": the value starts with -
    argv += ["--", f"{env_line} sh {out}/guest.sh"]
    env = dict(os.environ, PATH=f"{VENV / 'bin'}:{os.environ.get('PATH', '/usr/bin:/bin')}")
    log(f"booting {kernel} with virtme-ng (no KVM, {cpus} CPUs, {memory}); output in {out}")
    t0 = time.monotonic()
    stop = threading.Event()
    threads = [
        threading.Thread(target=_follow, args=(out / "guest.log", stop, sys.stderr), daemon=True),
        threading.Thread(target=_follow, args=(out / "cmd.log", stop, sys.stdout), daemon=True),
    ]
    for t in threads:
        t.start()
    proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
    try:
        vng_out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        vng_out, _ = proc.communicate()
        stop.set()
        for t in threads:
            t.join()
        raise HarnessError(f"VM run timed out after {timeout:.0f} s (see {out})") from None
    except BaseException:  # SIGTERM (see main) or Ctrl-C: the VM is in a session of its own, stop it too
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        raise
    finally:
        stop.set()
        for t in threads:
            t.join()
    elapsed = time.monotonic() - t0
    rc_file = out / "rc"
    if not rc_file.exists():
        tail = vng_out.decode(errors="replace")[-3000:]
        raise HarnessError(f"the VM did not run the command (vng exit {proc.returncode}, {elapsed:.0f} s):\n{tail}")
    rc = int(rc_file.read_text().strip() or 99)
    log(f"VM run finished in {elapsed:.0f} s, command exit status {rc}")
    if rc in (90, 91):
        raise HarnessError("vcan could not be set up inside the VM (see the guest log above)")
    shutil.rmtree(out, ignore_errors=True)
    return rc


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mode", choices=("auto", "native", "vm"), default="auto", help="auto: native if vcan works")
    p.add_argument("--timeout", type=float, default=720.0, help="whole run, s (default 720)")
    p.add_argument("--cpus", type=int, default=2, help="VM CPUs (default 2)")
    p.add_argument("--memory", default="2G", help="VM memory (default 2G)")
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="-- command to run (default: pytest -q tests/vcan)")
    args = p.parse_args(argv)
    # scripts/test.sh stops its background VM part with SIGTERM: exit through run_vm's cleanup (no orphan VM)
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    cmd = cmd or DEFAULT_CMD
    try:
        reason = native_vcan_reason() if args.mode != "vm" else "VM forced"
        if reason is None:
            return run_native(cmd, args.timeout)
        if args.mode == "native":
            raise HarnessError(f"native vcan unavailable: {reason}")
        log(f"native vcan unavailable ({reason}): using a VM")
        return run_vm(cmd, args.timeout, args.cpus, args.memory)
    except HarnessError as exc:
        print(f"[vcan] FAILED: {exc}", file=sys.stderr, flush=True)
        return 3


if __name__ == "__main__":
    sys.exit(main())
