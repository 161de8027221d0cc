#!/usr/bin/env bash
# Run a command where real SocketCAN vcan interfaces exist, and exit with its status.
#
#   tools/vcan-vm.sh [COMMAND [ARG...]]
#
# Without a command it runs the vcan suite, and only that folder (collecting the whole tests/ tree would
# import torch, onnx and hypothesis in the guest for nothing):
#   .venv/bin/python -m pytest -q -n 0 -m vcan tests/vcan
#
# On a Linux host whose kernel has vcan (and we are root), vcan0 and vcan1 are created and the command runs
# directly. Otherwise (the CI and development machines: no CONFIG_CAN), a stock Debian kernel boots in QEMU
# with software emulation, the host's root filesystem is shared into the guest over 9p and chrooted into, so
# the project checkout and its .venv run unchanged; vcan0/vcan1 are brought up there and the command runs in
# the project directory. Recipe and measurements: docs/vcan-in-qemu.md.
#
# Python in the guest: imports over 9p cost a round trip per file lookup in an emulated machine, so before
# the command runs, the guest copies the virtual environment's Python standard library and site-packages
# (without torch, onnx and the other training-only packages, which the vcan suite never imports) into its
# own RAM (tmpfs) and mounts the copies over the originals, inside the guest only. BRAKESENSE_VM_STAGE=0
# turns that off (then everything is read over 9p, as a command that needs torch in the guest requires).
#
# Environment: BRAKESENSE_VCAN_VM=1 forces the VM even where vcan exists; BRAKESENSE_VM_TIMEOUT (seconds,
# default 2400) bounds the guest; BRAKESENSE_VM_CACHE (default ~/.cache/brakesense-vcan) keeps the kernel;
# BRAKESENSE_VM_STAGE (default 1), above.
set -euo pipefail

die() { echo "vcan-vm: error: $*" >&2; exit 3; }
project=$(cd "$(dirname "$0")/.." && pwd)
[ $# -ge 1 ] || set -- .venv/bin/python -m pytest -q -n 0 -m vcan tests/vcan

setup_vcan_here() {
  for ifc in vcan0 vcan1; do
    ip link show "$ifc" > /dev/null 2>&1 || ip link add dev "$ifc" type vcan
    ip link set up "$ifc"
  done
}

# 1. A host that has vcan: no VM.
if [ "${BRAKESENSE_VCAN_VM:-0}" != 1 ] && [ "$(id -u)" = 0 ] && { modprobe vcan 2> /dev/null || true; } &&
   { ip link show vcan0 > /dev/null 2>&1 || ip link add dev vcan0 type vcan 2> /dev/null; }; then
  setup_vcan_here
  sysctl -qw net.core.rmem_default=4194304 net.core.rmem_max=8388608 2> /dev/null || true
  echo "vcan-vm: this kernel has vcan; running directly" >&2
  cd "$project" && exec "$@"
fi

# 2. Otherwise boot a guest. Host tools from Debian packages (nothing else is installed on the host).
need=()
command -v qemu-system-x86_64 > /dev/null || need+=(qemu-system-x86)
[ -x /bin/busybox ] && /bin/busybox --list 2> /dev/null | grep -qx insmod || need+=(busybox-static)
command -v modprobe > /dev/null && command -v depmod > /dev/null || need+=(kmod)
command -v candump > /dev/null || need+=(can-utils)
command -v ip > /dev/null && command -v tc > /dev/null || need+=(iproute2)
command -v cpio > /dev/null || need+=(cpio)
if [ ${#need[@]} -gt 0 ]; then
  echo "vcan-vm: installing ${need[*]}" >&2
  [ "$(id -u)" = 0 ] || die "need root to apt-get install ${need[*]} (or install them yourself)"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${need[@]}" > /dev/null ||
    { apt-get update -q > /dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${need[@]}" > /dev/null; } ||
    die "apt-get install ${need[*]} failed"
fi

cache=${BRAKESENSE_VM_CACHE:-$HOME/.cache/brakesense-vcan}
mkdir -p "$cache"
# The kernel package name changes with Debian point releases: resolve it from the metapackage.
pkg=$(apt-cache depends linux-image-amd64 2> /dev/null | awk '/Depends: linux-image-[0-9]/ {print $2; exit}')
[ -n "$pkg" ] || die "cannot resolve linux-image-amd64 (is apt configured?)"
kver=${pkg#linux-image-}
# The initramfs depends on this script too: a changed script builds a fresh one.
kdir="$cache/$kver-$(sha256sum "$0" | cut -c1-12)"
if [ ! -f "$kdir/initrd.img" ]; then
  echo "vcan-vm: preparing kernel $kver" >&2
  work=$(mktemp -d "$cache/prep.XXXXXX")
  (cd "$work" && apt-get download "$pkg" > /dev/null 2>&1) || die "apt-get download $pkg failed"
  dpkg -x "$work"/*.deb "$work/root"
  depmod -b "$work/root" "$kver"
  # sch_plug: a transmit queue that holds frames until released (the full-send-buffer test)
  mods="virtio_pci virtio_blk 9pnet_virtio 9p overlay virtio_rng vcan can_raw can_bcm can_gw vxcan sch_plug"
  list=$(for m in $mods; do modprobe -d "$work/root" -S "$kver" --show-depends "$m"; done |
         awk '$1 == "insmod" {print $2}' | awk '!seen[$0]++')
  init="$work/initramfs"
  mkdir -p "$init"/{bin,proc,sys,dev,mnt,modules}
  cp /bin/busybox "$init/bin/busybox"
  : > "$init/modules.list"
  for f in $list; do cp "$f" "$init/modules/"; echo "/modules/$(basename "$f")" >> "$init/modules.list"; done
  cat > "$init/init" <<'INIT'
#!/bin/busybox sh
/bin/busybox --install -s /bin
mount -t proc proc /proc && mount -t sysfs sys /sys && mount -t devtmpfs dev /dev
for m in $(cat /modules.list); do insmod "$m" || echo "vcan-vm guest: insmod $m failed"; done
rundir=$(sed -n 's/.*brakesense.rundir=\([^ ]*\).*/\1/p' /proc/cmdline)
mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000,cache=loose hostroot /mnt || { echo "vcan-vm guest: 9p mount failed"; poweroff -f; }
mount -t proc proc /mnt/proc && mount -t sysfs sys /mnt/sys && mount -o bind /dev /mnt/dev
mkdir -p /dev/shm /dev/pts
mount -t tmpfs shm /mnt/dev/shm && mount -t devpts pts /mnt/dev/pts && mkdir -p /mnt/dev/shm/tmp
chroot /mnt /bin/bash "$rundir/guest.sh" > /dev/console 2>&1
echo "$?" > "/mnt$rundir/rc.guest"
sync
poweroff -f
INIT
  chmod +x "$init/init"
  mkdir -p "$kdir"
  cp "$work/root/boot/vmlinuz-$kver" "$kdir/vmlinuz"
  (cd "$init" && find . | cpio -o -H newc --quiet | gzip -1) > "$kdir/initrd.img"
  rm -rf "$work"
fi

rundir=$(mktemp -d /var/tmp/brakesense-vcan.XXXXXX)
trap 'rm -rf "$rundir"' EXIT
stage_src=()
drives=()
if [ "${BRAKESENSE_VM_STAGE:-1}" = 1 ] && [ -x "$project/.venv/bin/python" ]; then
  # Python's library and the venv's packages as plain tar archives attached read-only as virtio disks: the
  # guest untars them into RAM (bulk reads from a disk, instead of a 9p round trip per file lookup)
  mapfile -t stage_src < <("$project/.venv/bin/python" -c 'import sysconfig as s; p = s.get_paths(); print(p["stdlib"]); print(p["purelib"])')
  [ ${#stage_src[@]} -eq 2 ] || die "cannot ask $project/.venv/bin/python for its library paths (BRAKESENSE_VM_STAGE=0 skips staging)"
  tar -C "${stage_src[0]}" --exclude=./site-packages --exclude=./test --exclude=./idlelib --exclude=./tkinter \
    --exclude=./turtledemo --exclude=./ensurepip -cf "$rundir/stdlib.tar" .
  tar -C "${stage_src[1]}" --exclude=./torch --exclude=./torchgen --exclude=./functorch --exclude='./nvidia*' \
    --exclude=./triton --exclude=./sympy --exclude=./networkx --exclude=./onnx --exclude=./pip \
    -cf "$rundir/purelib.tar" .
  drives=(-drive "file=$rundir/stdlib.tar,if=virtio,format=raw,readonly=on"
          -drive "file=$rundir/purelib.tar,if=virtio,format=raw,readonly=on")
fi
{
  echo '#!/bin/bash'
  # temporary files on a guest tmpfs (AF_UNIX sockets and FIFOs do not work on 9p); not over /tmp, which
  # may hold the checkout itself
  echo 'export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin TMPDIR=/dev/shm/tmp HOME=/root'
  echo 'export BRAKESENSE_IN_VCAN_VM=1 PYTHONDONTWRITEBYTECODE=1'
  echo 'ip link set lo up'
  echo 'sysctl -qw net.core.rmem_default=4194304 net.core.rmem_max=8388608'
  echo 'for i in vcan0 vcan1; do ip link add dev $i type vcan && ip link set up $i || exit 90; done'
  if [ ${#stage_src[@]} -gt 0 ]; then
    # the interpreter's library and the venv's packages from the tar archives attached as disks (see header)
    echo 'stage() { d=/dev/shm/stage-${1##*/}; mkdir -p "$d" && tar -C "$d" -xf "$1" && mount --bind "$d" "$2"; }'
    echo 't0=$(date +%s%N)'
    printf 'stage /dev/vda %q || echo "vcan-vm guest: staging %q failed; reading it over 9p"\n' \
      "${stage_src[0]}" "${stage_src[0]}"
    printf 'stage /dev/vdb %q || echo "vcan-vm guest: staging %q failed; reading it over 9p"\n' \
      "${stage_src[1]}" "${stage_src[1]}"
    echo 'echo "vcan-vm guest: Python staged in RAM in $(( ($(date +%s%N) - t0) / 1000000 )) ms"'
  fi
  printf 'cd %q || exit 91\n' "$project"
  printf '%q ' "$@"; echo
} > "$rundir/guest.sh"

echo "vcan-vm: booting Debian kernel $kver in QEMU (software emulation; about 20x slower than the host)" >&2
set +e
timeout "${BRAKESENSE_VM_TIMEOUT:-2400}" qemu-system-x86_64 \
  -accel tcg,thread=multi,tb-size=512 -cpu max -m 3G -smp 2 -nodefaults -display none -no-reboot \
  -serial stdio -kernel "$kdir/vmlinuz" -initrd "$kdir/initrd.img" \
  -append "console=ttyS0 quiet loglevel=3 panic=-1 brakesense.rundir=$rundir" \
  -fsdev local,id=hr,path=/,security_model=none,multidevs=remap \
  -device virtio-9p-pci,fsdev=hr,mount_tag=hostroot \
  -device virtio-rng-pci "${drives[@]}" < /dev/null
qemu_rc=$?
set -e
if [ ! -f "$rundir/rc.guest" ]; then
  die "the guest did not run the command (QEMU exit $qemu_rc; 124 means it timed out): see the console output above"
fi
rc=$(cat "$rundir/rc.guest")
echo "vcan-vm: command exited with $rc" >&2
exit "$rc"
