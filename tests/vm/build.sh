#!/usr/bin/env bash
# Build the vcan test VM once: a Debian bookworm kernel (linux-image-6.1.0-*-amd64, the
# flavour with CAN and 9p) and a busybox initramfs with the virtio-9p and CAN modules.
# Result in $AGRO_VCAN_CACHE (default ~/.cache/agro-vcan-vm): vmlinuz, initramfs.gz, stamp.
# Installs qemu-system-x86, busybox-static and can-utils with apt-get when they are missing
# (needs root). Prints one line naming what is missing and exits 3 when the VM cannot be built.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
cache=${AGRO_VCAN_CACHE:-$HOME/.cache/agro-vcan-vm}
modules="virtio virtio_ring virtio_pci_legacy_dev virtio_pci_modern_dev virtio_pci netfs fscache
9pnet 9pnet_virtio 9p can can-raw can-bcm can-dev vcan vxcan"
stamp_text="$(cat "$here/init" "$here/mkinitramfs.py" "$here/build.sh" | sha256sum | cut -c1-16)"

cant() { echo "vcan-test: cannot build the VM: $*" >&2; exit 3; }

if [ -f "$cache/stamp" ] && [ "$(cat "$cache/stamp")" = "$stamp_text" ] \
        && [ -f "$cache/vmlinuz" ] && [ -f "$cache/initramfs.gz" ] \
        && command -v qemu-system-x86_64 >/dev/null && command -v candump >/dev/null; then
    exit 0
fi

need=()
command -v qemu-system-x86_64 >/dev/null || need+=(qemu-system-x86)
[ -x /bin/busybox ] && /bin/busybox --list 2>/dev/null | grep -qx insmod \
    && ! ldd /bin/busybox >/dev/null 2>&1 || need+=(busybox-static)
command -v candump >/dev/null || need+=(can-utils)
if [ "${#need[@]}" -gt 0 ]; then
    [ "$(id -u)" = 0 ] || cant "${need[*]} not installed and not root (apt-get install -y ${need[*]})"
    command -v apt-get >/dev/null || cant "${need[*]} not installed and no apt-get on this machine"
    echo "vcan-test: apt-get install ${need[*]}" >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${need[@]}" </dev/null >&2 \
        || { DEBIAN_FRONTEND=noninteractive apt-get update -q </dev/null >&2 \
             && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${need[@]}" \
                </dev/null >&2; } \
        || cant "apt-get install ${need[*]} failed"
fi

command -v apt-cache >/dev/null || cant "no apt-cache: the kernel comes from Debian's linux-image-6.1.0-*-amd64"
pkg=$(apt-cache depends linux-image-amd64 2>/dev/null | sed -n 's/^ *Depends: \(linux-image-6\.1\.0-[0-9]*-amd64\)$/\1/p' | head -1)
[ -n "$pkg" ] || pkg=$(apt-cache search --names-only '^linux-image-6\.1\.0-[0-9]+-amd64$' | cut -d' ' -f1 | sort -V | tail -1)
[ -n "$pkg" ] || cant "no linux-image-6.1.0-*-amd64 package known to apt (is this Debian bookworm? apt-get update?)"

work=$(mktemp -d "${TMPDIR:-/tmp}/agro-vcan-build.XXXXXX")
trap 'rm -rf "$work"' EXIT
echo "vcan-test: apt-get download $pkg (~70 MB)" >&2
(cd "$work" && apt-get download -q "$pkg" </dev/null >&2 2>&1) || cant "apt-get download $pkg failed"
dpkg-deb -x "$work"/"$pkg"_*.deb "$work/x" || cant "dpkg-deb -x failed"
kver=$(ls "$work/x/lib/modules")
root="$work/root"
mkdir -p "$root"/{bin,proc,sys,dev,modules,host}
cp /bin/busybox "$root/bin/busybox"
ln -s busybox "$root/bin/sh"
cp "$here/init" "$root/init"
chmod 755 "$root/init"
: > "$root/modules.order"
for m in $modules; do
    f=$(find "$work/x/lib/modules/$kver" -name "$m.ko" -o -name "$m.ko.xz" | head -1)
    [ -n "$f" ] || cant "module $m.ko not in $pkg"
    case "$f" in
        *.xz) xz -dc "$f" > "$root/modules/$m.ko" ;;
        *) cp "$f" "$root/modules/$m.ko" ;;
    esac
    echo "$m" >> "$root/modules.order"
done
mkdir -p "$cache"
python3 "$here/mkinitramfs.py" "$root" "$cache/initramfs.gz.new"
cp "$work/x/boot/vmlinuz-$kver" "$cache/vmlinuz.new"
mv "$cache/initramfs.gz.new" "$cache/initramfs.gz"
mv "$cache/vmlinuz.new" "$cache/vmlinuz"
echo "$pkg" > "$cache/kernel-package"
echo "$stamp_text" > "$cache/stamp"
echo "vcan-test: VM built in $cache ($pkg, $(du -sh "$cache" | cut -f1))" >&2
