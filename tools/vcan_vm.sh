#!/usr/bin/env bash
# Run the SocketCAN half of the test suite on a real vcan0, for hosts whose kernel has no AF_CAN.
#
# Boots Debian's kernel over this host's own root filesystem in a small VM (virtme-ng, software
# emulation: REFERENCE section 1 found KVM hangs at boot here), and inside it, in one boot:
#   1. modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0
#   2. TEST_SOCKETCAN=1 pytest tests/platform/test_transport.py      (the back-to-back tests on vcan0)
#   3. hil run etb --transport socketcan (lockstep) with `candump -L vcan0` capturing the bus and
#      the README's `candump -L vcan0 | cantools decode dbc/etb.dbc` decoding it
#   4. canplayer -I run_unix/frames.log vcan0=CHANNEL (the unix run's log; CHANNEL its name there)
#   5. hil run etb+winch --transport socketcan: both targets on vcan0 as one CAN FD bus (MTU 72)
#   5b. hil run etb --flash IMAGE@0.1 --set secoc=on --can-fd 2 --transport socketcan: a UDS
#       download inside a run whose control frames are authenticated (SecOC, 16-byte CAN FD)
#   5c. hil ecu alone on vcan0 and hil flash (udsoncan over can-isotp on SocketCAN) into it:
#       reported, not a pass/fail check: on the emulated CPU the ECU's first answer to the
#       dependency check (now a 0x78) came later than the tester's default P2 (75 ms), so
#       the tool runs with --p2-ms 1000 here (a slow ECU's tester setting)
#   6. the same lockstep run once per injection run of `tests/vcan_check.py plan` (from the
#      DBC files, four runs): cangen/cansend put random, 29-bit, remote, wrong-length, error and
#      bad-E2E frames on vcan0 while it goes
# and then, back on the host, `tests/vcan_check.py check` compares: candump saw exactly the
# frames of the run's own frames.log, equal to the unix transport's; the decode and the replay;
# every injected run's trace equals the clean run's (or ends with the injected message's E2E
# DTC), with every foreign frame counted in its metrics.json.
#
#   tools/vcan_vm.sh [--install]      (--install: apt/pip the VM tools first; needs root)
#   HIL_PYTHON=/path/to/venv/bin/python tools/vcan_vm.sh   (default: this checkout's .venv)
#
# Exit status: 0 all passed; 1 a check failed; 3 the VM could not be started here (no tools or
# no kernel image): nothing was tested, which the caller may treat as a skip.
set -uo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)
py="${HIL_PYTHON:-$repo/.venv/bin/python}"
t_start=$(date +%s)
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

# Before the VM: the scenario on the unix transport (the reference, and the log canplayer
# replays inside) and the injection plan.
scenario="--profile step --duration 0.6 --seed 4"
# the injection runs go longer: the plan's ~36 cangen/cansend starts take seconds in the VM, and
# every injected frame must reach a run that is still ticking (checked: its last progress line)
inj_scenario="--profile step --duration 3 --seed 4"
inj_end="3.00 / 3.00 s simulated"
HIL_CAN_DIR="$work/can-host" "$py" -m hil.cli run etb $scenario --transport unix \
  --channel vcanref --no-plot --out "$work/run_unix" >"$work/run_unix.out" 2>&1 \
  || { echo "vcan-vm: the unix run failed"; tail -5 "$work/run_unix.out"; exit 1; }
"$py" tests/vcan_check.py plan "$work/plan.txt" || exit 1
# both targets on one CAN FD bus: the unix reference of the run inside
sys_scenario="--duration 0.4 --seed 4"
HIL_CAN_DIR="$work/can-host" "$py" -m hil.cli run etb+winch $sys_scenario --transport unix \
  --channel vcansys --no-plot --out "$work/sys_unix" >"$work/sys_unix.out" 2>&1 \
  || { echo "vcan-vm: the unix etb+winch run failed"; tail -5 "$work/sys_unix.out"; exit 1; }

# a flash inside a lockstep run (the bench's flash tool, UDS on ISO-TP) on a bus with SecOC:
# the unix reference
flash_scenario="--profile step --duration 0.8 --seed 4 --set secoc=on --can-fd 2 --flash $work/flash.img@0.1"
# an image with a slower position loop (pos_bandwidth_hz 4, not 10): new PID gains; one with
# SecOC on for that run (the image keeps the bus's setting), one without for hil flash
sed 's/^pos_bandwidth_hz = .*/pos_bandwidth_hz = 4.0/' firmware/etb/default_calibration.toml \
  >"$work/flash_plain_cal.toml"
sed 's/^secoc = .*/secoc = true/' "$work/flash_plain_cal.toml" >"$work/flash_cal.toml"
for img in flash flash_plain; do
  "$py" -m hil.cli image build --target etb --cal "$work/${img}_cal.toml" \
    --version 1.3.0 --out "$work/$img.img" >"$work/${img}_img.out" 2>&1 \
    || { echo "vcan-vm: hil image build failed"; tail -5 "$work/${img}_img.out"; exit 1; }
done
HIL_CAN_DIR="$work/can-host" "$py" -m hil.cli run etb $flash_scenario --transport unix \
  --channel vcanflash --no-plot --out "$work/flash_unix" >"$work/flash_unix.out" 2>&1 \
  || { echo "vcan-vm: the unix --flash run failed"; tail -5 "$work/flash_unix.out"; exit 1; }

{ printf 'repo=%q work=%q py=%q scenario=%q inj_scenario=%q inj_end=%q sys_scenario=%q flash_scenario=%q\n' \
    "$repo" "$work" "$py" "$scenario" "$inj_scenario" "$inj_end" "$sys_scenario" "$flash_scenario"
  cat <<'INSIDE'
set -u
cd "$repo"
echo booted >"$work/booted"
t0=$(date +%s)
stamp() { echo "$1 $(( $(date +%s) - t0 )) s" >>"$work/times.txt"; }
# before a candump is stopped: wait until its log has not grown for 0.5 s (at most 60 s); a
# starved VM's candump can still hold frames in its socket buffer, and SIGINT drops them
settle() {
  local last=-1 size
  for _ in $(seq 120); do
    size=$(stat -c %s "$1" 2>/dev/null || echo 0)
    [ "$size" = "$last" ] && return 0
    last=$size
    sleep 0.5
  done
}
# MTU 72: vcan0 carries CAN FD frames too (the etb+winch run); classic frames are unchanged
modprobe vcan && ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 \
  && ip link set up vcan0 || exit 10
# readers here are slow (software emulation): a 16 MiB receive buffer per socket, so that
# candump, or a pipe into a cantools that is still starting, loses no frame
sysctl -qw net.core.rmem_max=16777216 net.core.rmem_default=16777216
# unixcan sockets cannot live on the 9p-shared folder: use the guest's own tmpfs
export HIL_CAN_DIR=$(mktemp -d /dev/shm/hilcan.XXXXXX)
export MPLCONFIGDIR="$work/mpl"
# the 9p-shared /tmp cannot keep unlinked temporary files open (pytest capture needs that)
export TMPDIR=$HIL_CAN_DIR
export PATH="$(dirname "$py"):$PATH"  # cantools, as the README calls it
# a child imports numpy and cantools in 20 s to minutes here (software emulation, shared host)
export HIL_CHILD_READY_TIMEOUT_S=600
TEST_SOCKETCAN=1 "$py" -m pytest -q -p no:cacheprovider --basetemp=$HIL_CAN_DIR/pt \
  tests/platform/test_transport.py >"$work/pytest.out" 2>&1
echo $? >"$work/pytest.rc"
stamp pytest

# the clean run: candump -L, and the README's candump | cantools decode, beside it; cantools
# takes a minute to start here: probe frames (id 7FF, not on the bus) until it decodes one
( candump -L vcan0 & echo $! >"$work/decode.pid"; wait ) \
  | PYTHONUNBUFFERED=1 cantools decode dbc/etb.dbc >"$work/decoded.txt" 2>&1 &
decode=$!
for _ in $(seq 300); do
  cansend vcan0 7FF#
  grep -q " 7FF# ::" "$work/decoded.txt" && break
  sleep 1
done
candump -L vcan0 >"$work/candump.log" 2>&1 &
dump=$!
sleep 1
"$py" -m hil.cli run etb $scenario --transport socketcan --channel vcan0 --no-plot \
  --out "$work/run_vcan" >"$work/run.out" 2>&1
echo $? >"$work/run.rc"
settle "$work/candump.log"
settle "$work/decoded.txt"
kill -INT $dump "$(cat "$work/decode.pid")"; wait $dump $decode
stamp clean-run

# canplayer: the unix run's log onto vcan0 (nothing else on it now), as candump sees it
ch=$(awk 'NR == 1 {print $2}' "$work/run_unix/frames.log")
candump -L vcan0 >"$work/replay.log" 2>&1 &
dump=$!
sleep 0.5
canplayer -I "$work/run_unix/frames.log" "vcan0=$ch" >"$work/canplayer.out" 2>&1
echo $? >"$work/canplayer.rc"
settle "$work/replay.log"
kill -INT $dump; wait $dump
stamp canplayer

# both ECUs and plants on vcan0 as one CAN FD bus (1/5 Mbit/s, every frame FD)
"$py" -m hil.cli run etb+winch $sys_scenario --transport socketcan --channel vcan0 --no-plot \
  --out "$work/sys_vcan" >"$work/sys.out" 2>&1
echo $? >"$work/sys.rc"
stamp etb+winch-fd

# a flash inside a lockstep run on vcan0 (UDS requests and answers on the bus with the loop)
"$py" -m hil.cli run etb $flash_scenario --transport socketcan --channel vcan0 --no-plot \
  --out "$work/flash_vcan" >"$work/flash.out" 2>&1
echo $? >"$work/flash.rc"
stamp flash

# hil flash, the workshop tool (udsoncan over can-isotp on SocketCAN), into an ECU alone
"$py" -m hil.cli ecu --target etb --transport socketcan --channel vcan0 --nvm "$work/ecu_nvm" \
  >"$work/ecu.out" 2>"$work/ecu.err" &
ecu=$!
for _ in $(seq 600); do grep -q "booted" "$work/ecu.out" && break; sleep 0.5; done
timeout 300 "$py" -m hil.cli flash --target etb --image "$work/flash_plain.img" \
  --transport socketcan --channel vcan0 --p2-ms 1000 >"$work/hilflash.out" 2>&1
echo $? >"$work/hilflash.rc"
kill -INT $ecu; wait $ecu
stamp hil-flash

# foreign frames: the injection scenario once clean, then once per injection run of the plan,
# the injection started once the run is ticking (its quiet-bus check is behind it: the plant
# prints its progress)
"$py" -m hil.cli run etb $inj_scenario --transport socketcan --channel vcan0 --no-plot \
  --out "$work/inj_clean" >"$work/inj_clean.out" 2>&1
stamp inject-clean
for r in $(cut -d' ' -f1 "$work/plan.txt" | uniq); do
  d="$work/inj/$r"
  mkdir -p "$d"
  candump -L vcan0,0:0,#FFFFFFFF >"$d/candump.log" 2>&1 &  # error frames too
  dump=$!
  "$py" -m hil.cli run etb $inj_scenario --transport socketcan --channel vcan0 --no-plot \
    --out "$d" >"$d/run.out" 2>&1 &
  run=$!
  while kill -0 $run 2>/dev/null && ! grep -q "s simulated" "$d/run.out"; do sleep 0.1; done
  grep "^$r " "$work/plan.txt" | while read -r _ tool args; do
    case $tool in
      cangen) cangen vcan0 $args -v >>"$d/injected.txt" 2>>"$d/inject.err" \
                || echo "cangen vcan0 $args: exit status $?" >>"$d/inject.err" ;;
      cansend) if cansend vcan0 "$args" 2>>"$d/inject.err"; then
                 echo "  vcan0  $args" >>"$d/injected.txt"
               else
                 echo "cansend vcan0 $args failed" >>"$d/inject.err"
               fi ;;
    esac
  done
  sleep 0.5  # the plant must still be ticking: every injected frame has been read
  grep -q "$inj_end" "$d/run.out" || echo yes >"$d/while_running"
  wait $run
  echo $? >"$d/run.rc"
  settle "$d/candump.log"
  kill -INT $dump; wait $dump
  stamp "inject $r"
done
INSIDE
} >"$work/inside.sh"

echo "vcan-vm: booting $kernel (software emulation, ~30 s) ..."
t_boot=$(date +%s)
timeout 1800 vng --disable-kvm --rwdir "$work" --rwdir /tmp --run "$kernel" --user root \
  --exec "bash $work/inside.sh" >"$work/vng.log" 2>&1
if [ ! -f "$work/booted" ]; then
  echo "vcan-vm: the VM did not start"; tail -5 "$work/vng.log"; exit 3
fi
echo "vcan-vm: the VM ran $(( $(date +%s) - t_boot )) s ($(tr '\n' ',' <"$work/times.txt" | sed 's/,$//; s/,/, /g'))"

fail=0
echo "--- TEST_SOCKETCAN=1 pytest tests/platform/test_transport.py (in the VM, on vcan0)"
tail -n 3 "$work/pytest.out"
[ "$(cat "$work/pytest.rc" 2>/dev/null)" = 0 ] || fail=1
echo "--- hil run etb --transport socketcan --channel vcan0 (lockstep, in the VM)"
cat "$work/run.out" | grep -vE "simulated," | head -n 20
[ "$(cat "$work/run.rc" 2>/dev/null)" = 0 ] || fail=1
[ "$(cat "$work/canplayer.rc" 2>/dev/null)" = 0 ] || { echo "canplayer failed:"; cat "$work/canplayer.out"; fail=1; }
echo "--- hil run etb+winch --transport socketcan --channel vcan0 (CAN FD, lockstep, in the VM)"
grep -vE "simulated," "$work/sys.out" | tail -n 4
[ "$(cat "$work/sys.rc" 2>/dev/null)" = 0 ] || fail=1
echo "--- hil run etb --flash IMAGE@0.1 --transport socketcan --channel vcan0 (in the VM)"
grep -vE "simulated," "$work/flash.out" | tail -n 3
[ "$(cat "$work/flash.rc" 2>/dev/null)" = 0 ] || fail=1
echo "--- hil ecu + hil flash --transport socketcan --channel vcan0 (in the VM; reported only)"
cat "$work/ecu.out" "$work/ecu.err" 2>/dev/null | tail -n 3
tail -n 3 "$work/hilflash.out" 2>/dev/null
echo "hil flash exit status $(cat "$work/hilflash.rc" 2>/dev/null || echo none)"
echo "--- host: candump vs frames.log, the unix transport, decode, canplayer, flash, foreign frames"
"$py" tests/vcan_check.py check "$work" || fail=1
echo "--- cantools decode of the first candump frames"
head -n 12 "$work/decoded.txt"
echo "vcan-vm: $(( $(date +%s) - t_start )) s in all"
[ $fail = 0 ] && echo "vcan-vm: all passed" || echo "vcan-vm: FAILED"
exit $fail
