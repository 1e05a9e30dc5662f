#!/usr/bin/env bash
# One-time, idempotent set-up for a fresh Debian machine (called by `make setup`):
#   1. Debian packages for offscreen EGL rendering (Mesa's software renderer) and FFmpeg;
#   2. the MuJoCo 3.17.0 shared library, taken from PyPI's `mujoco==3.17.0` wheel and
#      checksum-verified, into third_party/mujoco/lib (ignored by git);
#   3. .cargo/config.toml (ignored) so that plain `cargo build` / `cargo test` find the
#      library at build time (MUJOCO_DYNAMIC_LINK_DIR) and at run time (rpath).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)

MUJOCO_VERSION=3.17.0
# The cp311 manylinux_2_28 wheel is fetched whatever the local Python is, so the hash is fixed.
WHEEL_SHA256=d66928d86a2d1b601bbaa4dc11db50214d17d5301bb8afd84721313b67ff0874
LIB_SHA256=23496b023ee80fb61ab71167e94bc649f9941710fde96b18bb8204fb332523ad
APT_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri ffmpeg)

say() { printf '[setup] %s\n' "$*"; }

# 1. apt packages --------------------------------------------------------------------
missing=()
for p in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
    say "installing Debian packages: ${missing[*]}"
    sudo_cmd=""
    [ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
    $sudo_cmd apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
    say "Debian packages present: ${APT_PACKAGES[*]}"
fi

# 2. MuJoCo shared library -----------------------------------------------------------
libdir="$root/third_party/mujoco/lib"
lib="$libdir/libmujoco.so.$MUJOCO_VERSION"
if [ -f "$lib" ] && echo "$LIB_SHA256  $lib" | sha256sum -c --status; then
    say "MuJoCo $MUJOCO_VERSION present in $libdir"
else
    say "fetching MuJoCo $MUJOCO_VERSION from PyPI's mujoco wheel"
    tmp=$(mktemp -d)
    trap 'rm -rf "$tmp"' EXIT
    echo "mujoco==$MUJOCO_VERSION --hash=sha256:$WHEEL_SHA256" > "$tmp/req.txt"
    python3 -m pip download --quiet --no-deps --require-hashes -r "$tmp/req.txt" -d "$tmp" \
        --only-binary=:all: --platform manylinux_2_28_x86_64 --python-version 3.11 \
        --implementation cp --abi cp311
    mkdir -p "$libdir"
    python3 - "$tmp"/mujoco-*.whl "$tmp/lib.so" <<PY
import sys, zipfile
with zipfile.ZipFile(sys.argv[1]) as z, open(sys.argv[2], "wb") as out:
    out.write(z.read("mujoco/libmujoco.so.$MUJOCO_VERSION"))
PY
    echo "$LIB_SHA256  $tmp/lib.so" | sha256sum -c --status \
        || { echo "[setup] error: libmujoco.so.$MUJOCO_VERSION checksum mismatch" >&2; exit 1; }
    mv "$tmp/lib.so" "$lib"
fi
ln -sfn "libmujoco.so.$MUJOCO_VERSION" "$libdir/libmujoco.so"

# 3. cargo configuration -------------------------------------------------------------
mkdir -p .cargo
cfg=".cargo/config.toml"
want=$(cat <<TOML
# Written by scripts/setup.sh (make setup); not tracked: paths are this checkout's.
[env]
MUJOCO_DYNAMIC_LINK_DIR = "$libdir"

[target.x86_64-unknown-linux-gnu]
rustflags = ["-C", "link-arg=-Wl,-rpath,$libdir"]
TOML
)
if [ "$(cat "$cfg" 2>/dev/null)" != "$want" ]; then
    printf '%s\n' "$want" > "$cfg"
    say "wrote $cfg"
fi
say "done"
