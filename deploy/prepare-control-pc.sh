#!/usr/bin/env bash
# Prepare a Linux control PC for the shaking-table controller service.  Idempotent: run it
# again after an update; it never overwrites a configuration in /etc/shaketable.
#
#   sudo deploy/prepare-control-pc.sh --hil      HIL on this PC: vcan0 + the plant simulator
#   sudo deploy/prepare-control-pc.sh --rig      the real rig: can0 at 1 Mbit/s
#   deploy/prepare-control-pc.sh --hil --dry-run print every step, change nothing (no root)
#   deploy/prepare-control-pc.sh --bring-up vcan0|can0   only bring the CAN link up (used at
#                                                        boot by shaketable-can@.service)
#
# Steps: the shaketable system user; the CAN interface (now, and at every boot); rtprio and
# memlock limits; /etc/shaketable/ configs from deploy/config/; the systemd units.  CPU
# isolation is only suggested (kernel command line), never applied: that is the owner's call
# and needs a reboot.  See deploy/README.md.
set -euo pipefail

SCRIPT_DIR=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
PREFIX=/opt/shaketable          # where the repository (and its .venv) is installed
ETC=/etc/shaketable
STATE=/var/lib/shaketable
SVC_USER=shaketable
BITRATE=1000000
RT_CPUS=2,3                     # CPUs the units pin to (controller 3, simulator 2)
MODE=""
DRY_RUN=0
BRING_UP=""

usage() {
    # The header comment of this file, up to its first non-comment line.
    awk 'NR > 1 && !/^#/ { exit } NR > 1 { sub(/^# ?/, ""); print }' "$0"
    cat <<EOF

Options:
  --hil | --rig        set-up to prepare (one is required, unless --bring-up)
  --dry-run            print what would be done; change nothing
  --prefix DIR         installed repository with its .venv (default $PREFIX)
  --can IFACE          CAN interface (default vcan0 with --hil, can0 with --rig)
  --bitrate N          CAN bit rate of a real interface [bit/s] (default $BITRATE)
  --cpus LIST          CPUs to isolate in the printed kernel hints (default $RT_CPUS)
  --bring-up IFACE     only bring IFACE up (vcanN: create it; canN: set the bit rate)
EOF
}

die() { echo "prepare-control-pc: error: $*" >&2; exit 2; }
say() { echo "== $*"; }

# One command, shown before it runs; in a dry run only shown.
run() {
    if [ "$DRY_RUN" = 1 ]; then
        echo "would run: $*"
    else
        echo "+ $*"
        "$@"
    fi
}

# Install a file from deploy/ unless the target exists and must be kept (operator's edits).
install_file() {  # src dest mode [keep]
    local src=$1 dest=$2 mode=$3 keep=${4:-}
    if [ -n "$keep" ] && [ -e "$dest" ]; then
        echo "   keep $dest (exists; compare with $src after an update)"
        return
    fi
    run install -D -m "$mode" "$src" "$dest"
}

IFACE=""
while [ $# -gt 0 ]; do
    case "$1" in
        --hil) MODE=hil ;;
        --rig) MODE=rig ;;
        --dry-run) DRY_RUN=1 ;;
        --prefix) PREFIX=${2:?--prefix needs a directory}; shift ;;
        --can) IFACE=${2:?--can needs an interface name}; shift ;;
        --bitrate) BITRATE=${2:?--bitrate needs a number}; shift ;;
        --cpus) RT_CPUS=${2:?--cpus needs a list such as 2,3}; shift ;;
        --bring-up) BRING_UP=${2:?--bring-up needs an interface name}; shift ;;
        -h|--help) usage; exit 0 ;;
        *) usage >&2; die "unknown option $1" ;;
    esac
    shift
done

[[ "$BITRATE" =~ ^[0-9]+$ ]] && [ "$BITRATE" -gt 0 ] || die "--bitrate must be a positive integer, got $BITRATE"
[[ "$RT_CPUS" =~ ^[0-9]+([,-][0-9]+)*$ ]] || die "--cpus must be a CPU list such as 2,3 or 2-3, got $RT_CPUS"

if [ "$DRY_RUN" = 0 ] && [ "$(id -u)" != 0 ]; then
    die "run as root (sudo $0 ...), or add --dry-run to see the steps"
fi

# -- CAN --------------------------------------------------------------------------------------
bring_up() {  # iface
    local ifc=$1
    [[ "$ifc" =~ ^[A-Za-z0-9_.-]{1,15}$ ]] || die "not an interface name: $ifc"
    case "$ifc" in
        vcan*)
            # A virtual bus for HIL: the simulator and the service on one PC, no hardware.
            run modprobe vcan
            if [ "$DRY_RUN" = 1 ] || ! ip link show dev "$ifc" >/dev/null 2>&1; then
                run ip link add dev "$ifc" type vcan
            else
                echo "   $ifc exists"
            fi
            run ip link set up "$ifc"
            ;;
        *)
            # A real adapter: the bit rate can only change while the link is down.  No
            # restart-ms: after bus-off the master reports a driver fault (interlock) and the
            # link is brought back deliberately, not behind the controller's back.
            if [ "$DRY_RUN" = 0 ] && ! ip link show dev "$ifc" >/dev/null 2>&1; then
                die "no CAN interface $ifc (is the adapter plugged in and its driver loaded? ip -details link)"
            fi
            run ip link set "$ifc" down
            run ip link set "$ifc" type can bitrate "$BITRATE"
            run ip link set up "$ifc"
            ;;
    esac
}

if [ -n "$BRING_UP" ]; then
    bring_up "$BRING_UP"
    exit 0
fi

[ -n "$MODE" ] || { usage >&2; die "choose --hil (vcan0 + simulator) or --rig (can0)"; }
[ -n "$IFACE" ] || { [ "$MODE" = hil ] && IFACE=vcan0 || IFACE=can0; }
if [ "$MODE" = rig ] && [[ "$IFACE" == vcan* ]]; then
    die "--rig needs a real CAN interface (can0), got $IFACE"
fi

# Preflight: everything that can fail is checked before the first change, so a refused run
# leaves the PC exactly as it was.
if [ "$DRY_RUN" = 0 ] && [[ "$IFACE" != vcan* ]] && ! ip link show dev "$IFACE" >/dev/null 2>&1; then
    die "no CAN interface $IFACE (is the adapter plugged in and its driver loaded? ip -details link); nothing was changed"
fi
for f in sysusers.d/shaketable.conf limits.d/99-shaketable.conf config/hil-vcan0.toml \
         config/rig-can0.toml config/rig.toml plant-sim/hil-vcan0.toml systemd/shaketable-controller.service \
         systemd/shaketable-plant-sim.service systemd/shaketable-can@.service; do
    [ -r "$SCRIPT_DIR/$f" ] || die "missing $SCRIPT_DIR/$f: run this script from the repository's deploy/ folder"
done

echo "prepare-control-pc: $MODE set-up, CAN $IFACE, repository $PREFIX$([ "$DRY_RUN" = 1 ] && echo ', DRY RUN: nothing is changed')"

say "1/6 system user $SVC_USER"
if [ "$DRY_RUN" = 0 ] && getent passwd "$SVC_USER" >/dev/null; then
    echo "   $SVC_USER exists"
elif command -v systemd-sysusers >/dev/null 2>&1; then
    install_file "$SCRIPT_DIR/sysusers.d/shaketable.conf" /etc/sysusers.d/shaketable.conf 0644
    run systemd-sysusers /etc/sysusers.d/shaketable.conf
else
    run useradd --system --user-group --home-dir "$STATE" --no-create-home \
        --shell /usr/sbin/nologin --comment "Shaking-table controller" "$SVC_USER"
fi
run install -d -m 0750 -o "$SVC_USER" -g "$SVC_USER" "$STATE"

say "2/6 CAN interface $IFACE"
bring_up "$IFACE"
if [[ "$IFACE" == vcan* ]]; then
    # Load the vcan module at every boot; shaketable-can@ then creates the interface.
    if [ "$DRY_RUN" = 1 ]; then
        echo "would write: /etc/modules-load.d/shaketable-vcan.conf (vcan)"
    else
        echo "+ write /etc/modules-load.d/shaketable-vcan.conf"
        echo vcan > /etc/modules-load.d/shaketable-vcan.conf
    fi
fi

say "3/6 real-time limits (rtprio 90, memlock unlimited for group $SVC_USER)"
install_file "$SCRIPT_DIR/limits.d/99-shaketable.conf" /etc/security/limits.d/99-shaketable.conf 0644

say "4/6 configuration in $ETC"
run install -d -m 0755 "$ETC"
if [ "$MODE" = hil ]; then
    install_file "$SCRIPT_DIR/config/hil-vcan0.toml" "$ETC/controller.toml" 0644 keep
    install_file "$SCRIPT_DIR/plant-sim/hil-vcan0.toml" "$ETC/plant-sim.toml" 0644 keep
else
    install_file "$SCRIPT_DIR/config/rig-can0.toml" "$ETC/controller.toml" 0644 keep
fi
# The rig description the controller config names ([rig] path = "rig.toml", beside it): the
# nominal 6 t table; on a real rig, fill it in from the table's data and calibration sheets.
install_file "$SCRIPT_DIR/config/rig.toml" "$ETC/rig.toml" 0644 keep
if [ "$IFACE" != vcan0 ] && [ "$IFACE" != can0 ]; then
    echo "   note: set channel = \"$IFACE\" in $ETC/controller.toml$([ "$MODE" = hil ] && echo " and $ETC/plant-sim.toml")"
fi

say "5/6 systemd units"
UNITS="shaketable-controller.service shaketable-can@.service"
[ "$MODE" = hil ] && UNITS="$UNITS shaketable-plant-sim.service"
for u in $UNITS; do
    if [ "$PREFIX" = /opt/shaketable ]; then
        install_file "$SCRIPT_DIR/systemd/$u" "/etc/systemd/system/$u" 0644
    elif [ "$DRY_RUN" = 1 ]; then
        echo "would write: /etc/systemd/system/$u (with /opt/shaketable -> $PREFIX)"
    else
        echo "+ write /etc/systemd/system/$u (with /opt/shaketable -> $PREFIX)"
        sed "s#/opt/shaketable#$PREFIX#g" "$SCRIPT_DIR/systemd/$u" > "/etc/systemd/system/$u"
    fi
done
run systemctl daemon-reload
run systemctl enable "shaketable-can@$IFACE.service"
if [ ! -x "$PREFIX/.venv/bin/shaketable" ]; then
    echo "   note: $PREFIX/.venv/bin/shaketable is missing: install the repository there first"
    echo "         (git clone ... $PREFIX && cd $PREFIX && ./run test), see deploy/README.md"
fi

say "6/6 checks and CPU isolation hints (not applied)"
if uname -v | grep -q PREEMPT_RT; then
    echo "   kernel: PREEMPT_RT ($(uname -r))"
else
    echo "   kernel: $(uname -r) is not PREEMPT_RT; for the rig install one (Debian: linux-image-rt-amd64)"
fi
echo "   suggested kernel command line (GRUB_CMDLINE_LINUX in /etc/default/grub, then update-grub, reboot):"
echo "       isolcpus=$RT_CPUS nohz_full=$RT_CPUS rcu_nocbs=$RT_CPUS irqaffinity=0"
cmdline=$(cat /proc/cmdline 2>/dev/null || true)
for k in isolcpus nohz_full rcu_nocbs; do
    if [[ " $cmdline " == *" $k="* ]]; then
        echo "   $k: already set ($(tr ' ' '\n' <<<"$cmdline" | grep "^$k=" | head -1))"
    else
        echo "   $k: not set"
    fi
done
echo "   the units pin the controller to CPU 3 and the simulator to CPU 2 (CPUAffinity=); keep them"
echo "   inside the isolated list, and check the timing with: shaketable bench loop"
echo
echo "next:"
if [ "$MODE" = hil ]; then
    echo "   systemctl enable --now shaketable-plant-sim.service shaketable-controller.service"
else
    echo "   systemctl enable --now shaketable-controller.service"
fi
echo "   journalctl -u shaketable-controller -f          # its JSON log"
echo "   $PREFIX/.venv/bin/shaketable ctl status         # the operator console"
