#!/usr/bin/env bash
# run_in_guest.sh - run one command inside a small QEMU guest that has a real
# SocketCAN interface `vcan0`.
#
# Why: the kernel of our development/CI machines has no AF_CAN and no vcan
# module, so SocketCAN code (python-can's `socketcan` interface, kernel
# receive filters, ENOBUFS back-pressure, link down/up, device removal) cannot
# be exercised on the host.  This script boots a stock Debian 6.1 kernel under
# QEMU (TCG; KVM is not used), shares the host's `/` read-only over virtio-9p,
# puts a throw-away tmpfs overlay on top (writes are discarded), creates and
# brings up `vcan0`, chroots into the host tree and runs the command there.
# The guest has no network except `lo` and `vcan0` (qemu runs with -nic none).
#
# Usage:
#   tools/vcan_guest/run_in_guest.sh [--timeout SECONDS] [--workdir DIR]
#       [--env NAME=VALUE]... [--9p-opts OPTS] [--no-overlay] -- COMMAND [ARGS...]
#   tools/vcan_guest/run_in_guest.sh --prepare   # install/build only, no boot
#
# Output: the command's stdout and stderr, merged (it is the guest's serial
# console).  Exit status: the command's; 124 on timeout (default 300 s, for the
# whole qemu run including boot); 125 when the guest cannot be had or set up
# (qemu/busybox not installable, no kernel package, boot failure).
#
# Environment inside the guest: only PATH, HOME, CI, ROS_DOMAIN_ID,
# ROS_AUTOMATIC_DISCOVERY_RANGE, PYTHONPATH (when set on the host), plus
# PYTHONDONTWRITEBYTECODE=1, VCAN_GUEST=1, XDG_CACHE_HOME=/tmp/.cache, and
# whatever --env NAME=VALUE gives (which overrides).
#
# Cache: .cache/vcan_guest/ at the repository root (git-ignored): the kernel
# (from Debian's newest linux-image-6.1.0-N-amd64, via `apt-get download`)
# and an initramfs (busybox-static + modules).  Rebuilt only when missing; the
# initramfs name carries the kernel version and a hash of init.sh and this
# script's module list.  `rm -rf .cache/vcan_guest` forces a fresh build.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
CACHE="${VCAN_GUEST_CACHE:-$REPO/.cache/vcan_guest}"
INIT_TEMPLATE="$HERE/init.sh"

# Modules to load in the guest (dependencies are added and ordered
# automatically).  Optional ones are loaded when the kernel has them.
MODULES_REQUIRED="virtio_pci 9pnet_virtio 9p overlay can can-raw can-dev vcan sch_tbf"
MODULES_OPTIONAL="virtio-rng can-bcm can-isotp can-gw vxcan sch_netem"

PASS_ENV="PATH HOME CI ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE PYTHONPATH"
DEFAULT_9P_OPTS="msize=512000,cache=loose"

die() { echo "vcan_guest: $*" >&2; exit 125; }
log() { [ -n "${VCAN_GUEST_QUIET:-}" ] || echo "vcan_guest: $*" >&2; }

usage() {
    sed -n '2,/^set -euo/{/^set -euo/d;s/^# \{0,1\}//;p}' "$0" >&2
    exit "${1:-2}"
}

timeout_s=300
workdir="$PWD"
ninep_opts="$DEFAULT_9P_OPTS"
overlay=1
prepare_only=0
declare -a extra_env=()

while [ $# -gt 0 ]; do
    case "$1" in
        --timeout) [ $# -ge 2 ] || usage; timeout_s="$2"; shift 2 ;;
        --timeout=*) timeout_s="${1#*=}"; shift ;;
        --workdir) [ $# -ge 2 ] || usage; workdir="$2"; shift 2 ;;
        --workdir=*) workdir="${1#*=}"; shift ;;
        --env) [ $# -ge 2 ] || usage; extra_env+=("$2"); shift 2 ;;
        --env=*) extra_env+=("${1#*=}"); shift ;;
        --9p-opts) [ $# -ge 2 ] || usage; ninep_opts="$2"; shift 2 ;;
        --no-overlay) overlay=0; shift ;;
        --prepare) prepare_only=1; shift ;;
        -h|--help) usage 0 ;;
        --) shift; break ;;
        *) echo "vcan_guest: unknown option: $1" >&2; usage ;;
    esac
done

if [ "$prepare_only" = 0 ] && [ $# -eq 0 ]; then
    echo "vcan_guest: no command given" >&2
    usage
fi
[[ "$ninep_opts" =~ ^[A-Za-z0-9_=,.]*$ ]] || die "bad --9p-opts: $ninep_opts"
[[ "$timeout_s" =~ ^[0-9]+([.][0-9]+)?$ ]] || die "bad --timeout: $timeout_s"
for e in "${extra_env[@]+"${extra_env[@]}"}"; do
    [[ "$e" =~ ^[A-Za-z_][A-Za-z0-9_]*= ]] || die "bad --env (want NAME=VALUE): $e"
done
if [ "$prepare_only" = 0 ]; then
    wd="$(cd "$workdir" 2>/dev/null && pwd)" || die "no such workdir: $workdir"
    workdir="$wd"
fi

# ---------------------------------------------------------------- tools ----
apt_updated=0
apt_update_once() {
    [ "$apt_updated" = 1 ] && return 0
    apt_updated=1
    apt-get update -qq >/dev/null 2>&1 || true
}

ensure_tools() {
    local need=()
    command -v qemu-system-x86_64 >/dev/null 2>&1 || need+=(qemu-system-x86)
    busybox_static_ok || need+=(busybox-static)
    [ ${#need[@]} -eq 0 ] && return 0
    [ "$(id -u)" = 0 ] || die "missing ${need[*]} and not root to apt-get install it"
    log "installing ${need[*]} (apt-get)"
    apt_update_once
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        "${need[@]}" >"$CACHE/apt-install.log" 2>&1 \
        || die "apt-get install ${need[*]} failed (see $CACHE/apt-install.log)"
    command -v qemu-system-x86_64 >/dev/null 2>&1 || die "qemu-system-x86_64 still missing after install"
}

# The initramfs needs Debian's static busybox at /bin/busybox.
busybox_static_ok() {
    [ -x /bin/busybox ] || return 1
    dpkg-query -W -f='${Status}' busybox-static 2>/dev/null | grep -q 'ok installed'
}

# ---------------------------------------------------------------- kernel ---
# Newest linux-image-6.1.0-N-amd64 known to apt: prints "NAME VERSION".
find_kernel_package() {
    local names name ver
    names="$(apt-cache pkgnames linux-image-6.1.0- 2>/dev/null \
             | grep -E '^linux-image-6\.1\.0-[0-9]+-amd64$' | sort -V -r || true)"
    if [ -z "$names" ]; then
        apt_update_once
        names="$(apt-cache pkgnames linux-image-6.1.0- 2>/dev/null \
                 | grep -E '^linux-image-6\.1\.0-[0-9]+-amd64$' | sort -V -r || true)"
    fi
    for name in $names; do
        ver="$(apt-cache policy "$name" 2>/dev/null | awk '/Candidate:/ {print $2}')"
        if [ -n "$ver" ] && [ "$ver" != "(none)" ]; then
            echo "$name $ver"
            return 0
        fi
    done
    return 1
}

# Prints the module file's dependencies: kmod's `modinfo -F depends` when
# installed, else the same field read straight from the .modinfo section
# (busybox modinfo needs a modules.dep, which we do not have).
ko_depends() {
    if [ -x /usr/sbin/modinfo ] || [ -x /sbin/modinfo ]; then
        PATH="/usr/sbin:/sbin:$PATH" modinfo -F depends "$1" | tr ',' ' '
        return
    fi
    LC_ALL=C tr '\0' '\n' <"$1" | LC_ALL=C grep -a '^depends=' | head -n1 \
        | cut -d= -f2 | tr ',' ' '
}

# Like the kernel's scripts/extract-vmlinux: find the compressed payload in
# the bzImage by its magic and decompress it; keep it if it is an ELF file
# with a PVH entry note (XEN_ELFNOTE_PHYS32_ENTRY; Debian has CONFIG_PVH=y).
extract_vmlinux() {
    local in="$1" out="$2" magic off
    for magic in '\xfd7zXZ\x00:xz -dc --single-stream' '\x1f\x8b\x08:gzip -dc' \
                 '\x28\xb5\x2f\xfd:zstd -qdc'; do
        for off in $(LC_ALL=C grep -obUaP "${magic%%:*}" "$in" 2>/dev/null | cut -d: -f1 | head -n 5); do
            tail -c +"$((off + 1))" "$in" | ${magic#*:} >"$out" 2>/dev/null
            if [ "$(head -c 4 "$out" | od -An -c | tr -d ' ')" = '177ELF' ] \
               && LC_ALL=C grep -qaF 'Xen' "$out"; then
                return 0
            fi
        done
    done
    return 1
}

ensure_kernel() {
    local kfile="$CACHE/kernel.txt"
    if [ -s "$kfile" ]; then
        read -r KPKG KVER <"$kfile"
        KDIR="$CACHE/kernel-$KVER"
        [ -s "$KDIR/vmlinuz" ] && [ -s "$KDIR/modules.order" ] && return 0
    fi
    local found
    found="$(find_kernel_package)" \
        || die "no linux-image-6.1.0-N-amd64 package found by apt-cache (is this Debian 12 with apt sources?)"
    read -r KPKG KVER <<<"$found"
    KDIR="$CACHE/kernel-$KVER"
    log "fetching kernel $KPKG=$KVER"
    local tmp; tmp="$(mktemp -d "$CACHE/tmp.kernel.XXXXXX")"
    (cd "$tmp" && apt-get -o APT::Sandbox::User=root download "$KPKG=$KVER" >"$tmp/download.log" 2>&1) \
        || { cat "$tmp/download.log" >&2; rm -rf "$tmp"; die "apt-get download $KPKG=$KVER failed"; }
    dpkg-deb -x "$tmp"/*.deb "$tmp/x" || { rm -rf "$tmp"; die "dpkg-deb -x failed"; }
    local kabi="${KPKG#linux-image-}"
    local mdir="$tmp/x/lib/modules/$kabi"
    [ -d "$mdir" ] || { rm -rf "$tmp"; die "no modules dir in $KPKG"; }
    mkdir -p "$tmp/out/modules"
    cp "$tmp"/x/boot/vmlinuz-* "$tmp/out/vmlinuz"

    # Resolve module files and dependencies; emit a topological load order.
    declare -A path=() state=()
    local order=()
    find_ko() { # name -> path (matches - and _ interchangeably)
        local n="$1" pat
        pat="$(echo "$n" | sed 's/[-_]/[-_]/g')"
        find "$mdir" -regextype posix-extended \
            -regex ".*/${pat}\.ko(\.xz|\.gz|\.zst)?" -print -quit
    }
    visit() { # name required(1|0)
        local n="${1//_/-}" req="$2" f d
        case "${state[$n]:-}" in done|busy) return 0 ;; esac
        f="$(find_ko "$1")"
        if [ -z "$f" ]; then
            [ "$req" = 1 ] && { echo "module $1 not found in $KPKG" >&2; return 1; }
            return 0
        fi
        state[$n]=busy
        local out="$tmp/out/modules/$n.ko"
        case "$f" in
            *.ko.xz) xz -dc "$f" >"$out" ;;
            *.ko.gz) gzip -dc "$f" >"$out" ;;
            *.ko.zst) zstd -qdc "$f" >"$out" ;;
            *) cp "$f" "$out" ;;
        esac
        for d in $(ko_depends "$out"); do visit "$d" 1 || return 1; done
        state[$n]=done
        order+=("$n")
    }
    local m
    for m in $MODULES_REQUIRED; do visit "$m" 1 || { rm -rf "$tmp"; die "kernel package lacks a needed module"; }; done
    for m in $MODULES_OPTIONAL; do visit "$m" 0; done
    printf '%s\n' "${order[@]}" >"$tmp/out/modules.order"
    # Uncompressed vmlinux for qemu's PVH direct boot: decompressing the
    # bzImage under TCG costs ~5 s per boot.
    extract_vmlinux "$tmp/out/vmlinuz" "$tmp/out/vmlinux" \
        || { rm -f "$tmp/out/vmlinux"; log "could not extract vmlinux; booting the bzImage (slower)"; }
    rm -rf "$KDIR"
    mv "$tmp/out" "$KDIR"
    rm -rf "$tmp"
    echo "$KPKG $KVER" >"$kfile"
}

# ------------------------------------------------------------- initramfs ---
ensure_initramfs() {
    local key
    key="$( { cat "$INIT_TEMPLATE"; echo "$MODULES_REQUIRED $MODULES_OPTIONAL";
              cat "$KDIR/modules.order"; dpkg-query -W busybox-static 2>/dev/null || true; } \
            | sha256sum | cut -c1-16)"
    INITRD="$CACHE/initramfs-$KVER-$key.cpio.gz"
    [ -s "$INITRD" ] && return 0
    log "building initramfs $(basename "$INITRD")"
    local tmp; tmp="$(mktemp -d "$CACHE/tmp.initrd.XXXXXX")"
    mkdir -p "$tmp/root/bin" "$tmp/root/lib/modules" "$tmp/root/proc" \
             "$tmp/root/sys" "$tmp/root/dev" "$tmp/root/tmp"
    cp /bin/busybox "$tmp/root/bin/busybox"
    cp "$INIT_TEMPLATE" "$tmp/root/init"
    chmod 755 "$tmp/root/init" "$tmp/root/bin/busybox"
    cp "$KDIR"/modules/*.ko "$tmp/root/lib/modules/"
    cp "$KDIR/modules.order" "$tmp/root/modules.order"
    (cd "$tmp/root" && find . -mindepth 1 | LC_ALL=C sort \
        | /bin/busybox cpio -o -H newc 2>/dev/null | gzip -6 >"$tmp/initrd.cpio.gz") \
        || { rm -rf "$tmp"; die "building the initramfs failed"; }
    mv "$tmp/initrd.cpio.gz" "$INITRD"
    rm -rf "$tmp"
    # Drop initramfs images of other keys.
    find "$CACHE" -maxdepth 1 -name 'initramfs-*.cpio.gz' ! -name "$(basename "$INITRD")" -delete
}

# ------------------------------------------------------------------ main ---
mkdir -p "$CACHE"
exec 9>"$CACHE/.lock"
flock 9
ensure_tools
ensure_kernel
ensure_initramfs
flock -u 9
exec 9>&-

if [ "$prepare_only" = 1 ]; then
    echo "vcan_guest: ready: kernel $KPKG $KVER, $(basename "$INITRD")"
    exit 0
fi

KERNEL_IMAGE="$KDIR/vmlinuz"
[ -s "$KDIR/vmlinux" ] && KERNEL_IMAGE="$KDIR/vmlinux"

jobdir="$(mktemp -d /tmp/vcan_guest.XXXXXX)"
cleanup() { [ -n "${VCAN_GUEST_KEEP:-}" ] && echo "vcan_guest: kept $jobdir" >&2 || rm -rf "$jobdir"; }
trap cleanup EXIT

# The job: cd, then exec the command with exactly the chosen environment.
declare -a envv=()
for n in $PASS_ENV; do
    [ -n "${!n+x}" ] && envv+=("$n=${!n}")
done
envv+=(PYTHONDONTWRITEBYTECODE=1 VCAN_GUEST=1 XDG_CACHE_HOME=/tmp/.cache)
envv+=("${extra_env[@]+"${extra_env[@]}"}")
{
    echo '#!/bin/bash'
    printf 'cd -- %q || { echo "vcan_guest: cannot cd to %q" >&2; exit 125; }\n' "$workdir" "$workdir"
    printf 'exec /usr/bin/env -i --'
    printf ' %q' "${envv[@]}"
    printf ' %q' "$@"
    printf '\n'
} >"$jobdir/job.sh"

nonce="$(od -An -N8 -tx1 /dev/urandom | tr -d ' \n')"
append="console=ttyS0 quiet loglevel=0 panic=-1 oops=panic mitigations=off"
append+=" tsc=reliable no_timer_check random.trust_cpu=on cryptomgr.notests init_on_alloc=0"
append+="${VCAN_GUEST_APPEND:+ $VCAN_GUEST_APPEND}"
append+=" vcan_job=$jobdir/job.sh vcan_nonce=$nonce vcan_9p=$ninep_opts vcan_overlay=$overlay"

qemu=(qemu-system-x86_64 -accel "tcg,thread=multi${VCAN_GUEST_TCG_OPTS:+,$VCAN_GUEST_TCG_OPTS}" -nodefaults -nic none
      -serial stdio -display none -no-reboot -m 1024 -smp "${VCAN_GUEST_SMP:-2}"
      -cpu "${VCAN_GUEST_CPU:-max}"
      -kernel "$KERNEL_IMAGE" -initrd "$INITRD" -append "$append"
      -virtfs local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap
      -device virtio-rng-pci)
[ -r /usr/share/qemu/qboot.rom ] && qemu+=(-bios /usr/share/qemu/qboot.rom)

# Stream the console to stdout; take the exit marker (and the empty line init
# prints before it) out of the stream and into $jobdir/rc.  qemu runs in the
# background so that INT/TERM reach the trap at once and stop the guest.
mkfifo "$jobdir/console"
awk -v marker="VCAN_GUEST_EXIT_${nonce}=" -v rcfile="$jobdir/rc" '
    {
        if ($0 == "") { if (held) print ""; held = 1; fflush(); next }
        if (index($0, marker) == 1) {
            print substr($0, length(marker) + 1) > rcfile; close(rcfile)
            held = 0; next
        }
        if (held) { print ""; held = 0 }
        print; fflush()
    }
    END { if (held) print "" }' <"$jobdir/console" &
awk_pid=$!
timeout -k 10 "$timeout_s" "${qemu[@]}" </dev/null >"$jobdir/console" 2>"$jobdir/qemu.err" &
qemu_pid=$!
stop_guest() { kill -TERM "$qemu_pid" 2>/dev/null; wait "$qemu_pid" 2>/dev/null; wait "$awk_pid" 2>/dev/null; }
trap 'stop_guest; echo "vcan_guest: interrupted" >&2; exit 130' INT
trap 'stop_guest; echo "vcan_guest: terminated" >&2; exit 143' TERM
set +e
wait "$qemu_pid"
qemu_rc=$?
wait "$awk_pid"
set -e
trap - INT TERM

if [ -s "$jobdir/rc" ]; then
    rc="$(head -n1 "$jobdir/rc")"
    [[ "$rc" =~ ^[0-9]+$ ]] || die "garbled exit marker from the guest: $rc"
    exit "$rc"
fi
if [ "$qemu_rc" = 124 ] || [ "$qemu_rc" = 137 ]; then
    echo "vcan_guest: timed out after ${timeout_s}s (command or boot did not finish)" >&2
    exit 124
fi
cat "$jobdir/qemu.err" >&2
die "guest ended without reporting an exit status (qemu exit $qemu_rc)"
