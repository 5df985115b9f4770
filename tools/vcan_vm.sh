#!/usr/bin/env bash
# Run the SocketCAN half of the test suite on a real vcan0, for hosts whose kernel has no AF_CAN.
#
# Boots Debian's kernel over this host's own root filesystem in a small VM (virtme-ng, software
# emulation: REFERENCE section 1 found KVM hangs at boot here), and inside it:
#   1. modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0
#   2. TEST_SOCKETCAN=1 pytest tests/platform/test_transport.py      (the back-to-back tests on vcan0)
#   3. hil run etb --transport socketcan (lockstep) with `candump -L vcan0` capturing the bus
# and then, back on the host, checks that candump saw exactly the frames of the run's own
# frames.log and that their payloads equal those of the same scenario on the unix transport.
#
#   tools/vcan_vm.sh [--install]      (--install: apt/pip the VM tools first; needs root)
#
# Exit status: 0 all passed; 1 a check failed; 3 the VM could not be started here (no tools or
# no kernel image): nothing was tested, which the caller may treat as a skip.
set -uo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)
py="$repo/.venv/bin/python"
work=$(mktemp -d /tmp/hil-vcan.XXXXXX)
trap '[ -n "${KEEP:-}" ] || rm -rf "$work"' EXIT

if [ "${1:-}" = "--install" ]; then
  (apt-get update -qq && apt-get install -y -qq --no-install-recommends qemu-system-x86 \
     linux-image-amd64 busybox-static kmod iproute2 can-utils) >"$work/apt.log" 2>&1 \
     || { echo "vcan-vm: apt-get install failed (see above)"; tail -5 "$work/apt.log"; exit 3; }
  [ -x /opt/hil-vng/bin/vng ] || { python3 -m venv /opt/hil-vng && \
     /opt/hil-vng/bin/pip install -q virtme-ng; } >"$work/pip.log" 2>&1 \
     || { echo "vcan-vm: pip install virtme-ng failed"; tail -5 "$work/pip.log"; exit 3; }
fi
export PATH="/opt/hil-vng/bin:$PATH"
kernel=$(ls /boot/vmlinuz-* 2>/dev/null | sort -V | tail -n 1)
if ! command -v vng >/dev/null || [ -z "$kernel" ] || ! command -v qemu-system-x86_64 >/dev/null
then
  echo "vcan-vm: no VM tooling here (vng, qemu-system-x86_64, /boot/vmlinuz-*); run with --install"
  exit 3
fi

cat >"$work/inside.sh" <<INSIDE
set -u
cd "$repo"
echo booted >"$work/booted"
modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0 || exit 10
# unixcan sockets cannot live on the 9p-shared folder: use the guest's own tmpfs
export HIL_CAN_DIR=\$(mktemp -d /dev/shm/hilcan.XXXXXX)
export MPLCONFIGDIR="$work/mpl"
# the 9p-shared /tmp cannot keep unlinked temporary files open (pytest capture needs that)
export TMPDIR=\$HIL_CAN_DIR
TEST_SOCKETCAN=1 "$py" -m pytest -q -p no:cacheprovider --basetemp=\$HIL_CAN_DIR/pt tests/platform/test_transport.py \
  >"$work/pytest.out" 2>&1
echo \$? >"$work/pytest.rc"
candump -L vcan0 >"$work/candump.log" 2>&1 &
dump=\$!
sleep 1
"$py" -m hil.cli run etb --profile step --duration 0.6 --seed 4 --transport socketcan \
  --channel vcan0 --no-plot --out "$work/run_vcan" >"$work/run.out" 2>&1
echo \$? >"$work/run.rc"
sleep 1
kill -INT \$dump; wait \$dump
INSIDE

echo "vcan-vm: booting $kernel (software emulation, ~30 s) ..."
timeout 900 vng --disable-kvm --rwdir "$work" --rwdir /tmp --run "$kernel" --user root \
  --exec "sh $work/inside.sh" >"$work/vng.log" 2>&1
if [ ! -f "$work/booted" ]; then
  echo "vcan-vm: the VM did not start"; tail -5 "$work/vng.log"; exit 3
fi

fail=0
echo "--- TEST_SOCKETCAN=1 pytest tests/platform/test_transport.py (in the VM, on vcan0)"
tail -n 3 "$work/pytest.out"
[ "$(cat "$work/pytest.rc" 2>/dev/null)" = 0 ] || fail=1
echo "--- hil run etb --transport socketcan --channel vcan0 (lockstep, in the VM)"
cat "$work/run.out" | grep -vE "simulated," | head -n 20
[ "$(cat "$work/run.rc" 2>/dev/null)" = 0 ] || fail=1
echo "--- host: the same scenario on the unix transport, and candump vs frames.log"
HIL_CAN_DIR="$work/can-host" "$py" -m hil.cli run etb --profile step --duration 0.6 --seed 4 \
  --transport unix --channel vcanref --no-plot --out "$work/run_unix" >/dev/null 2>&1 || fail=1
"$py" - "$work" <<'PY' || fail=1
import sys
from pathlib import Path

work = Path(sys.argv[1])


def frames(path, by_time=False):
    rows = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[0].startswith("("):
            rows.append((float(parts[0].strip("()")), parts[2]))
    if by_time:
        # vcan queues each frame on the sending CPU's backlog, so a reader can get two
        # senders' frames out of order; the kernel timestamp (taken at send) is causal.
        rows.sort(key=lambda r: r[0])
    return [frame for _, frame in rows]


dump = frames(work / "candump.log", by_time=True)
run = frames(work / "run_vcan" / "frames.log")
unix = frames(work / "run_unix" / "frames.log")
print(f"candump -L vcan0: {len(dump)} frames; frames.log (socketcan): {len(run)}; "
      f"frames.log (unix): {len(unix)}")
ok = True
if dump != run:
    print("MISMATCH: candump did not see exactly the frames of the run's log")
    ok = False
if run != unix:
    print("MISMATCH: socketcan and unix payload sequences differ")
    ok = False
if ok:
    print("candump == frames.log (socketcan) == frames.log (unix): payloads bit-identical")
sys.exit(0 if ok else 1)
PY
echo "--- cantools decode of the first candump frames"
head -n 2 "$work/candump.log" | "$py" -m cantools decode dbc/etb.dbc
[ $fail = 0 ] && echo "vcan-vm: all passed" || echo "vcan-vm: FAILED"
exit $fail
