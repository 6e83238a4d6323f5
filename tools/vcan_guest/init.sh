#!/bin/busybox sh
# /init of the vcan_guest initramfs (built by run_in_guest.sh; changing this
# file changes the cache key, so the initramfs is rebuilt automatically).
#
# The kernel passes unknown "name=value" boot parameters to init as
# environment variables; run_in_guest.sh sets:
#   vcan_job=/tmp/vcan_guest.XXXX/job.sh   host path of the job (seen over 9p)
#   vcan_nonce=<random>                    makes the exit marker unforgeable
#   vcan_9p=<extra 9p mount options>       e.g. cache=loose,msize=512000
#   vcan_overlay=1|0                       writable tmpfs overlay on / (default 1)
# The job's exit status is reported on the serial console as
#   VCAN_GUEST_EXIT_<nonce>=<rc>
# and the guest powers off.

/bin/busybox --install -s /bin
export PATH=/bin
umask 022

mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
# Raw console output: no \n -> \r\n translation, so the host sees the
# command's bytes unchanged.
stty -F /dev/console -onlcr 2>/dev/null

rc_marker() {
    sync
    printf '\nVCAN_GUEST_EXIT_%s=%s\n' "$vcan_nonce" "$1"
    poweroff -f
    echo o > /proc/sysrq-trigger
    sleep 5
}

fail() {
    echo "vcan_guest: guest setup failed: $*"
    rc_marker 125
}

echo 1 > /proc/sys/kernel/sysrq 2>/dev/null
echo 0 > /proc/sys/kernel/printk 2>/dev/null

# Modules, in dependency order (written by run_in_guest.sh).
while read -r m; do
    [ -n "$m" ] || continue
    insmod "/lib/modules/$m.ko" 2>/dev/null || echo "vcan_guest: insmod $m failed"
done < /modules.order

# Host root over 9p (read-only).
mkdir -p /lower /rw /newroot
opts="trans=virtio,version=9p2000.L,ro${vcan_9p:+,$vcan_9p}"
mount -t 9p -o "$opts" hostroot /lower || fail "mount 9p hostroot ($opts)"

root=/lower
if [ "${vcan_overlay:-1}" = 1 ]; then
    # A tmpfs overlay makes the whole tree writable; writes are discarded at
    # power-off.  Falls back to the read-only 9p root if overlay fails.
    mount -t tmpfs -o mode=755 tmpfs /rw
    mkdir -p /rw/upper /rw/work
    if mount -t overlay -o lowerdir=/lower,upperdir=/rw/upper,workdir=/rw/work,xino=off,redirect_dir=off,index=off,metacopy=off overlay /newroot 2>/dev/null; then
        root=/newroot
    else
        echo "vcan_guest: overlay on / failed, using read-only root"
    fi
fi

mount -t proc proc "$root/proc" || fail "mount proc"
mount -t sysfs sys "$root/sys" || fail "mount sysfs"
mount -t devtmpfs dev "$root/dev" || fail "mount devtmpfs"
mkdir -p "$root/dev/pts" "$root/dev/shm" 2>/dev/null
mount -t devpts -o newinstance,ptmxmode=0666 devpts "$root/dev/pts"
mount -t tmpfs -o mode=1777 tmpfs "$root/dev/shm"
mount -t tmpfs -o mode=755 tmpfs "$root/run"
# Copy the job out of the host tree (a tmpfs /tmp below may hide it).
[ -n "$vcan_job" ] && cp "/lower$vcan_job" "$root/run/vcan_guest_job.sh" \
    || fail "job file $vcan_job not readable"
if [ "$root" = /lower ]; then
    # Read-only root: only a fresh tmpfs /tmp is writable (hides host /tmp).
    mount -t tmpfs -o mode=1777 tmpfs "$root/tmp"
fi

hostname vcan-guest

# Network: loopback and vcan0 only (qemu runs with -nic none).
ip link set lo up
if ! ip link add dev vcan0 type vcan 2>/dev/null; then
    chroot "$root" /sbin/ip link add dev vcan0 type vcan \
        || fail "cannot create vcan0"
fi
ip link set vcan0 up || fail "cannot bring up vcan0"

chroot "$root" /bin/bash /run/vcan_guest_job.sh </dev/null
rc_marker $?
