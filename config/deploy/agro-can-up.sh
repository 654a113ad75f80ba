#!/usr/bin/env bash
# Bring the SocketCAN interfaces of an AGRO config up at their configured bitrate.
#
#   agro-can-up.sh [--dry-run] [--down] [CONFIG]      (default CONFIG: /etc/agro/agro.toml)
#
# Reads every [[can.bus]] whose uri is "socketcan:<ifname>" and runs, per interface:
#   ip link set <ifname> down
#   ip link set <ifname> type can bitrate <bitrate> restart-ms <RESTART_MS>
#   ip link set <ifname> txqueuelen <TXQUEUELEN>
#   ip link set <ifname> up
# --dry-run prints the commands instead of running them; --down only takes them down.
# The TOML is parsed by Python's tomllib (AGRO_PYTHON, default python3 >= 3.11), never by sed.
set -euo pipefail

RESTART_MS="${RESTART_MS:-100}"    # automatic restart after bus-off (ms); the firmware still faults
TXQUEUELEN="${TXQUEUELEN:-1000}"
PYTHON="${AGRO_PYTHON:-python3}"
DRY_RUN=0
DOWN=0
CONFIG=/etc/agro/agro.toml

usage() {
    echo "usage: $0 [--dry-run] [--down] [CONFIG]" >&2
    exit 2
}

while [ $# -gt 0 ]; do
    case "$1" in
        --dry-run) DRY_RUN=1 ;;
        --down) DOWN=1 ;;
        -h|--help) usage ;;
        -*) echo "$0: unknown option $1" >&2; usage ;;
        *) CONFIG="$1" ;;
    esac
    shift
done

if [ ! -r "$CONFIG" ]; then
    echo "$0: cannot read config $CONFIG" >&2
    exit 1
fi

run() {
    if [ "$DRY_RUN" -eq 1 ]; then
        echo "$*"
    else
        "$@"
    fi
}

# One line per SocketCAN bus: "<ifname> <bitrate>". Errors name the key and the value.
buses="$("$PYTHON" - "$CONFIG" <<'PY'
import sys, tomllib
path = sys.argv[1]
try:
    with open(path, "rb") as f:
        doc = tomllib.load(f)
except (OSError, tomllib.TOMLDecodeError) as exc:
    sys.exit(f"{path}: {exc}")
for i, bus in enumerate(doc.get("can", {}).get("bus", [])):
    uri, rate = bus.get("uri", ""), bus.get("bitrate", 1000000)
    if not isinstance(rate, int) or isinstance(rate, bool) or not 10000 <= rate <= 8000000:
        sys.exit(f"{path}: can.bus[{i}].bitrate: expected an integer in [10000, 8000000], found {rate!r}")
    kind, _, ifname = uri.partition(":")
    if kind == "socketcan":
        if not ifname.replace("_", "").replace("-", "").isalnum():
            sys.exit(f"{path}: can.bus[{i}].uri: bad interface name {ifname!r}")
        print(ifname, rate)
PY
)"

if [ -z "$buses" ]; then
    echo "$0: no socketcan buses in $CONFIG; nothing to do" >&2
    exit 0
fi

while read -r ifname bitrate; do
    [ -n "$ifname" ] || continue
    if [ "$DRY_RUN" -eq 0 ] && [ ! -e "/sys/class/net/$ifname" ]; then
        echo "$0: interface $ifname does not exist (CAN adapter missing or driver not loaded)" >&2
        exit 1
    fi
    run ip link set "$ifname" down
    if [ "$DOWN" -eq 1 ]; then
        continue
    fi
    run ip link set "$ifname" type can bitrate "$bitrate" restart-ms "$RESTART_MS"
    run ip link set "$ifname" txqueuelen "$TXQUEUELEN"
    run ip link set "$ifname" up
    if [ "$DRY_RUN" -eq 0 ]; then
        echo "$ifname: up at $bitrate bit/s" >&2
    fi
done <<< "$buses"
