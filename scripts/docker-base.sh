#!/usr/bin/env bash
# Build the Dockerfile's base image from Debian's own packages, for a machine that reaches Debian's package
# archive but no container registry: debootstrap a minimal root file system of this machine's Debian release,
# trim it the way Debian's "slim" images are trimmed, and import it into podman's storage.
#
#   scripts/docker-base.sh [IMAGE]      (default IMAGE: localhost/mpcu-base:<release>)
#   scripts/docker-base.sh --stamp      (print the label value an up-to-date image carries)
#
# Then: podman build --build-arg BASE_IMAGE=IMAGE ...   (scripts/docker-smoke.sh does both).
# Environment: PODMAN_OPTS (extra global podman options, e.g. --root/--storage-driver, as docker-smoke.sh passes),
# MPCU_BASE_SUITE (default: this machine's release), MPCU_BASE_MIRROR (default: the Debian archive this
# machine's apt uses), MPCU_BASE_CA_BUNDLE (default: this machine's CA bundle; empty: none). Needs root and
# debootstrap.
set -euo pipefail

ca_bundle="${MPCU_BASE_CA_BUNDLE-/etc/ssl/certs/ca-certificates.crt}"
# shellcheck source=/dev/null
suite="${MPCU_BASE_SUITE:-$(. /etc/os-release && echo "${VERSION_CODENAME:?no VERSION_CODENAME in /etc/os-release}")}"
# What the image is made from: this script, the release and the CA bundle (a label; docker-smoke.sh rebuilds on change).
stamp="$(cat "$0" "$ca_bundle" 2>/dev/null | { sha256sum; echo "$suite"; } | sha256sum | cut -c1-16)"
if [ "${1:-}" = --stamp ]; then echo "$stamp"; exit 0; fi
image="${1:-localhost/mpcu-base:$suite}"
read -r -a podman_opts <<< "${PODMAN_OPTS:-}"
pm() { podman "${podman_opts[@]}" "$@"; }

say() { printf '[docker-base] %s\n' "$*" >&2; }
die() { say "error: $*"; exit 1; }

[ "$(id -u)" = 0 ] || die "debootstrap needs root"
command -v debootstrap >/dev/null || die "debootstrap is missing (apt-get install debootstrap)"
command -v podman >/dev/null || die "podman is missing (apt-get install podman)"

# The archive this machine's apt already uses (deb822 .sources or a one-line sources.list entry), so no host name
# is written down here; debootstrap's own default when none is found.
mirror="${MPCU_BASE_MIRROR:-}"
if [ -z "$mirror" ]; then
    for f in /etc/apt/sources.list.d/debian.sources /etc/apt/sources.list.d/*.sources; do
        [ -f "$f" ] || continue
        mirror="$(awk -v suite="$suite" '
            /^[[:space:]]*$/ { if (uri != "" && hit) { print uri; exit } uri = ""; hit = 0; next }
            $1 == "URIs:" { uri = $2 }
            $1 == "Suites:" { for (i = 2; i <= NF; i++) if ($i == suite) hit = 1 }
            END { if (uri != "" && hit) print uri }' "$f" | head -n1)"
        [ -n "$mirror" ] && break
    done
fi
if [ -z "$mirror" ] && [ -f /etc/apt/sources.list ]; then
    mirror="$(awk -v suite="$suite" '$1 == "deb" && $3 == suite { print $2; exit }' /etc/apt/sources.list)"
fi

rootfs="$(mktemp -d "${TMPDIR:-/var/tmp}/mpcu-base-rootfs.XXXXXX")"
trap 'rm -rf --one-file-system "$rootfs"' EXIT

say "debootstrap $suite (minbase) from ${mirror:-the default mirror of debootstrap} into $rootfs"
start=$SECONDS
# shellcheck disable=SC2086 # $mirror is one word or nothing
nice -n 19 debootstrap --variant=minbase --components=main "$suite" "$rootfs" $mirror >"$rootfs.log" 2>&1 \
    || { tail -n 30 "$rootfs.log" >&2; rm -f "$rootfs.log"; die "debootstrap failed"; }
rm -f "$rootfs.log"

# apt sources: the same Debian suites as this machine (release, updates, security), else debootstrap's one line.
if [ -f /etc/apt/sources.list.d/debian.sources ]; then
    cp /etc/apt/sources.list.d/debian.sources "$rootfs/etc/apt/sources.list.d/debian.sources"
    rm -f "$rootfs/etc/apt/sources.list"
fi

# Trust what this machine trusts (a TLS-inspecting proxy's CA, say): its extra CAs where Debian's ca-certificates
# picks them up, its bundle, and pip (which otherwise uses its own copy of certifi) pointed at that bundle.
if [ -f "$ca_bundle" ]; then
    install -d "$rootfs/etc/ssl/certs" "$rootfs/usr/local/share/ca-certificates"
    cp "$ca_bundle" "$rootfs/etc/ssl/certs/ca-certificates.crt"
    find /usr/local/share/ca-certificates -maxdepth 1 -name '*.crt' -exec cp {} "$rootfs/usr/local/share/ca-certificates/" \;
    printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' > "$rootfs/etc/pip.conf"
fi

# Trim like Debian's slim images: no docs, man pages or translations from later installs; no apt caches.
cat > "$rootfs/etc/dpkg/dpkg.cfg.d/docker" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/groff/*
path-exclude /usr/share/info/*
path-exclude /usr/share/lintian/*
path-exclude /usr/share/linda/*
path-exclude /usr/share/locale/*
path-include /usr/share/locale/locale.alias
EOF
cat > "$rootfs/etc/apt/apt.conf.d/docker-clean" <<'EOF'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
Dir::Cache::pkgcache "";
Dir::Cache::srcpkgcache "";
EOF
printf 'Acquire::Languages "none";\n' > "$rootfs/etc/apt/apt.conf.d/docker-no-languages"
printf 'Acquire::GzipIndexes "true";\n' > "$rootfs/etc/apt/apt.conf.d/docker-gzip-indexes"
printf 'Apt::AutoRemove::SuggestsImportant "false";\n' > "$rootfs/etc/apt/apt.conf.d/docker-autoremove-suggests"
find "$rootfs/usr/share/doc" -mindepth 1 -not -name copyright -not -type d -delete 2>/dev/null || true
find "$rootfs/usr/share/doc" -mindepth 1 -type d -empty -delete 2>/dev/null || true
rm -rf "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* "$rootfs"/var/cache/apt/*.bin \
    "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/log/*.log \
    "$rootfs"/var/cache/ldconfig/aux-cache
# apt downloads as _apt into lists/partial: keep that folder as Debian's images have it.
chroot "$rootfs" sh -c 'install -d -o _apt -g root -m 700 /var/lib/apt/lists/partial'
find "$rootfs/usr/share/locale" -mindepth 1 -maxdepth 1 -not -name locale.alias -exec rm -rf {} + 2>/dev/null || true
: > "$rootfs/etc/machine-id"
rm -f "$rootfs/etc/hostname" "$rootfs/etc/resolv.conf"

chmod 755 "$rootfs"   # mktemp made it 0700: the image root must be traversable by its users
say "importing as $image"
tar -C "$rootfs" --numeric-owner -cf - . | pm import --quiet \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["bash"]' \
    --change "LABEL mpcu.base=$stamp" \
    --message "debootstrap --variant=minbase $suite" - "$image" >/dev/null
say "base image $image ready in $((SECONDS - start)) s"
