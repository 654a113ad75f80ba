#!/usr/bin/env bash
# Boot the vcan test VM (built by build.sh) and run one shell command inside it, chrooted
# into this machine's root (shared read-write over virtio-9p), with vcan0 and vcan1 up.
# Exit status = the command's; 124 when the VM timed out, 125 when it did not get as far
# as the command. The VM has no network card: nothing it sends can leave it.
#
# Usage: boot.sh 'command'       (run from any directory; the command starts in $PWD)
# Environment: AGRO_VCAN_CACHE (~/.cache/agro-vcan-vm), AGRO_VCAN_SMP (2), AGRO_VCAN_MEM_MB (1536),
#              AGRO_VCAN_TIMEOUT_S (1200), AGRO_VCAN_ACCEL (auto | tcg | kvm).
set -euo pipefail
cache=${AGRO_VCAN_CACHE:-$HOME/.cache/agro-vcan-vm}
[ $# -eq 1 ] || { echo "usage: boot.sh 'command'" >&2; exit 2; }
[ -f "$cache/vmlinuz" ] && [ -f "$cache/initramfs.gz" ] || { echo "vcan-test: no VM in $cache (run tests/vm/build.sh)" >&2; exit 125; }

accel=${AGRO_VCAN_ACCEL:-auto}
if [ "$accel" = auto ]; then
    accel=tcg
    # KVM only where the CPU advertises it and a probe boot works (a nested /dev/kvm may hang)
    if grep -qwE 'vmx|svm' /proc/cpuinfo && [ -r /dev/kvm ] && [ -w /dev/kvm ]; then
        if [ -f "$cache/kvm-ok" ]; then
            accel=kvm
        elif [ ! -f "$cache/kvm-broken" ]; then
            if AGRO_VCAN_ACCEL=kvm AGRO_VCAN_TIMEOUT_S=60 "$0" true >/dev/null 2>&1; then
                touch "$cache/kvm-ok"; accel=kvm
            else
                touch "$cache/kvm-broken"
            fi
        fi
    fi
fi
case "$accel" in
    kvm) accel_args=(-accel kvm -cpu host) ;;
    tcg) accel_args=(-accel tcg,thread=multi -cpu max) ;;
    *) echo "vcan-test: AGRO_VCAN_ACCEL must be auto, tcg or kvm, found '$accel'" >&2; exit 2 ;;
esac

run=$(mktemp -d "$cache/run.XXXXXX")
trap 'rm -rf "$run"' EXIT
{ echo "cd '$PWD' || exit 125"; echo "$1"; } > "$run/cmd"
echo 125 > "$run/rc"
echo "vcan-test: booting the VM ($accel, ${AGRO_VCAN_SMP:-2} vCPU)" >&2
set +e
timeout --foreground -k 10 "${AGRO_VCAN_TIMEOUT_S:-1200}" qemu-system-x86_64 \
    "${accel_args[@]}" -smp "${AGRO_VCAN_SMP:-2}" -m "${AGRO_VCAN_MEM_MB:-1536}" \
    -kernel "$cache/vmlinuz" -initrd "$cache/initramfs.gz" \
    -append "console=ttyS0 quiet loglevel=3 panic=-1 agro_run=$run/cmd" \
    -virtfs local,path=/,mount_tag=host,security_model=passthrough,multidevs=remap,id=host \
    -nic none -display none -monitor none -serial stdio -no-reboot </dev/null
qrc=$?
set -e
[ "$qrc" -eq 124 ] && { echo "vcan-test: VM timed out after ${AGRO_VCAN_TIMEOUT_S:-1200} s" >&2; exit 124; }
[ "$qrc" -eq 0 ] || { echo "vcan-test: qemu exited with $qrc" >&2; exit 125; }
exit "$(cat "$run/rc")"
