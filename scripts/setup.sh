#!/usr/bin/env bash
# Installs everything the caiac build and tests need into .native/ (ignored by git), from
# package registries only:
#   - libmujoco 3.17.0   from PyPI's mujoco==3.17.0 wheel       -> .native/mujoco/lib
#   - libtorch 2.13.0    from PyPI's torch==2.13.0 wheel         -> .native/libtorch
#       CPU mode (default): libc10, libtorch_cpu, libtorch, libgomp plus libcudart/libcupti
#       from the nvidia-cuda-runtime / nvidia-cuda-cupti wheels (libtorch_cpu links them).
#       CUDA mode (CAIAC_TORCH=cuda): the whole torch wheel with its NVIDIA dependencies,
#       installed with pip --target into .native/torch-cuda; LIBTORCH points at it.
#   - the Franka-Kitchen MJCF model and meshes from PyPI's gymnasium-robotics==1.4.1 wheel
#     (gymnasium_robotics/envs/assets/kitchen_franka/ only)      -> .native/kitchen_franka
#   - a Python virtual environment .native/venv with numpy, h5py, pyarrow, polars, minari[hdf5]
#     (and pillow, which its HDF5 storage imports) and Hugging Face datasets (LeRobot reads its
#     Parquet files with it; it brings pandas), used only to write test fixtures and as an
#     independent reader in interop tests.
# It is idempotent: each part is skipped when its stamp file records the expected version.
# Run it directly, or let scripts/test.sh and scripts/demo.sh run it on first use.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
NATIVE="$ROOT/.native"
DOWNLOADS="$NATIVE/downloads"
MUJOCO_VERSION="3.17.0"
TORCH_VERSION="2.13.0"
GYMROBOTICS_VERSION="1.4.1"
CUDART_SPEC="nvidia-cuda-runtime==13.0.96.*"
CUPTI_SPEC="nvidia-cuda-cupti==13.0.85.*"
PY_PACKAGES=("numpy>=2,<3" "h5py>=3.10,<4" "pyarrow>=18" "polars>=1.20" "minari[hdf5]==0.5.3" "pillow>=10" "datasets>=4,<5")
TORCH_MODE="${CAIAC_TORCH:-cpu}"

say() { echo "[setup] $*" >&2; }
die() {
    echo "[setup] error: $*" >&2
    exit 1
}

PYTHON="${PYTHON:-$(command -v python3 || true)}"
[ -n "$PYTHON" ] || die "python3 not found; it is needed to fetch wheels from PyPI (apt-get install python3 python3-venv)"
command -v unzip >/dev/null || die "unzip not found (apt-get install unzip)"

mkdir -p "$DOWNLOADS"

# pip_download SPEC [platform args...]: fetch one wheel (no dependencies) into downloads/.
pip_download() {
    local spec="$1"
    shift
    say "fetching $spec from PyPI"
    if ! "$PYTHON" -m pip download --quiet --no-deps --only-binary=:all: -d "$DOWNLOADS" "$@" "$spec" >&2; then
        die "could not download $spec from PyPI. Is the package registry reachable (pip config, proxy)? Rerun scripts/setup.sh when it is."
    fi
}

# wheel_for PATTERN: the downloaded wheel matching a glob, or empty.
wheel_for() { compgen -G "$DOWNLOADS/$1" | head -n1 || true; }

# The torch and mujoco wheels are per Python version, but the native libraries inside are
# identical; pin the tags so the same wheel is fetched whatever python3 this machine has.
WHEEL_TAGS=(--python-version 3.11 --platform manylinux_2_28_x86_64)

# ---------------------------------------------------------------- libmujoco
install_mujoco() {
    local dir="$NATIVE/mujoco/lib" stamp="$NATIVE/mujoco/VERSION"
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$MUJOCO_VERSION" ] && [ -e "$dir/libmujoco.so" ]; then
        say "libmujoco $MUJOCO_VERSION present"
        return
    fi
    local whl
    whl="$(wheel_for "mujoco-$MUJOCO_VERSION-*.whl")"
    [ -n "$whl" ] || pip_download "mujoco==$MUJOCO_VERSION" "${WHEEL_TAGS[@]}"
    whl="$(wheel_for "mujoco-$MUJOCO_VERSION-*.whl")"
    [ -n "$whl" ] || die "mujoco wheel missing after download"
    say "unpacking libmujoco.so.$MUJOCO_VERSION into .native/mujoco/lib"
    rm -rf "$NATIVE/mujoco.tmp" && mkdir -p "$NATIVE/mujoco.tmp/lib"
    unzip -q -j -o "$whl" "mujoco/libmujoco.so.$MUJOCO_VERSION" -d "$NATIVE/mujoco.tmp/lib"
    ln -sf "libmujoco.so.$MUJOCO_VERSION" "$NATIVE/mujoco.tmp/lib/libmujoco.so"
    echo "$MUJOCO_VERSION" >"$NATIVE/mujoco.tmp/VERSION"
    rm -rf "$NATIVE/mujoco" && mv "$NATIVE/mujoco.tmp" "$NATIVE/mujoco"
}

# ---------------------------------------------------------------- libtorch
install_libtorch_cpu() {
    local dir="$NATIVE/libtorch" stamp="$NATIVE/libtorch/VERSION"
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$TORCH_VERSION cpu" ] && [ -e "$dir/lib/libtorch_cpu.so" ]; then
        say "libtorch $TORCH_VERSION (cpu subset) present"
        return
    fi
    local whl cudart cupti
    whl="$(wheel_for "torch-$TORCH_VERSION-*.whl")"
    [ -n "$whl" ] || pip_download "torch==$TORCH_VERSION" "${WHEEL_TAGS[@]}"
    whl="$(wheel_for "torch-$TORCH_VERSION-*.whl")"
    cudart="$(wheel_for "nvidia_cuda_runtime-13.0.*.whl")"
    [ -n "$cudart" ] || pip_download "$CUDART_SPEC"
    cudart="$(wheel_for "nvidia_cuda_runtime-13.0.*.whl")"
    cupti="$(wheel_for "nvidia_cuda_cupti-13.0.*.whl")"
    [ -n "$cupti" ] || pip_download "$CUPTI_SPEC"
    cupti="$(wheel_for "nvidia_cuda_cupti-13.0.*.whl")"
    [ -n "$whl" ] && [ -n "$cudart" ] && [ -n "$cupti" ] || die "libtorch wheels missing after download"

    local tmp="$NATIVE/libtorch.tmp"
    rm -rf "$tmp" "$NATIVE/unpack.tmp" && mkdir -p "$tmp/lib" "$NATIVE/unpack.tmp"
    say "unpacking the CPU subset of libtorch $TORCH_VERSION (libc10, libtorch_cpu, libtorch, libgomp, headers)"
    unzip -q -o "$whl" 'torch/lib/libc10.so' 'torch/lib/libtorch_cpu.so' 'torch/lib/libtorch.so' \
        'torch/lib/libgomp.so.1' 'torch/include/*' -d "$NATIVE/unpack.tmp"
    mv "$NATIVE/unpack.tmp/torch/lib/"* "$tmp/lib/"
    mv "$NATIVE/unpack.tmp/torch/include" "$tmp/include"
    say "unpacking libcudart.so.13 and libcupti.so.13 (linked by libtorch_cpu, unused without a GPU)"
    unzip -q -j -o "$cudart" 'nvidia/cu13/lib/libcudart.so.13' -d "$tmp/lib"
    unzip -q -j -o "$cupti" 'nvidia/cu13/lib/libcupti.so.13' -d "$tmp/lib"
    rm -rf "$NATIVE/unpack.tmp"
    echo "$TORCH_VERSION" >"$tmp/build-version"
    echo "$TORCH_VERSION cpu" >"$tmp/VERSION"
    rm -rf "$dir" && mv "$tmp" "$dir"
}

install_libtorch_cuda() {
    local target="$NATIVE/torch-cuda" stamp="$NATIVE/torch-cuda/VERSION"
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$TORCH_VERSION cuda" ]; then
        say "libtorch $TORCH_VERSION (full CUDA wheel) present"
    else
        say "installing torch==$TORCH_VERSION with its NVIDIA libraries into .native/torch-cuda (~5 GB)"
        rm -rf "$target.tmp"
        "$PYTHON" -m pip install --quiet --no-compile --target "$target.tmp" "torch==$TORCH_VERSION" >&2 ||
            die "pip could not install torch==$TORCH_VERSION; is PyPI reachable?"
        echo "$TORCH_VERSION cuda" >"$target.tmp/VERSION"
        rm -rf "$target" && mv "$target.tmp" "$target"
    fi
    # LIBTORCH must be a directory with lib/ and include/: the wheel's torch/ is one.
    ln -sfn "torch-cuda/torch" "$NATIVE/libtorch-cuda"
}

# ---------------------------------------------------------------- Franka-Kitchen assets
install_kitchen_assets() {
    local dir="$NATIVE/kitchen_franka" stamp="$NATIVE/kitchen_franka/VERSION"
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "gymnasium-robotics $GYMROBOTICS_VERSION" ]; then
        say "Franka-Kitchen assets (gymnasium-robotics $GYMROBOTICS_VERSION) present"
        return
    fi
    local whl
    whl="$(wheel_for "gymnasium_robotics-$GYMROBOTICS_VERSION-*.whl")"
    [ -n "$whl" ] || pip_download "gymnasium-robotics==$GYMROBOTICS_VERSION"
    whl="$(wheel_for "gymnasium_robotics-$GYMROBOTICS_VERSION-*.whl")"
    [ -n "$whl" ] || die "gymnasium-robotics wheel missing after download"
    say "unpacking the Franka-Kitchen model (gymnasium_robotics/envs/assets/kitchen_franka) into .native/kitchen_franka"
    rm -rf "$NATIVE/unpack.tmp" "$dir.tmp" && mkdir -p "$NATIVE/unpack.tmp"
    unzip -q -o "$whl" 'gymnasium_robotics/envs/assets/kitchen_franka/*' -d "$NATIVE/unpack.tmp"
    mv "$NATIVE/unpack.tmp/gymnasium_robotics/envs/assets/kitchen_franka" "$dir.tmp"
    rm -rf "$NATIVE/unpack.tmp"
    echo "gymnasium-robotics $GYMROBOTICS_VERSION" >"$dir.tmp/VERSION"
    rm -rf "$dir" && mv "$dir.tmp" "$dir"
}

# ---------------------------------------------------------------- Python test environment
install_venv() {
    local venv="$NATIVE/venv" stamp="$NATIVE/venv/CAIAC_PACKAGES" want="${PY_PACKAGES[*]}"
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x "$venv/bin/python" ]; then
        say "python test environment present ($want)"
        return
    fi
    say "creating .native/venv with $want"
    rm -rf "$venv.tmp"
    "$PYTHON" -m venv "$venv.tmp" || die "python3 -m venv failed (apt-get install python3-venv)"
    "$venv.tmp/bin/python" -m pip install --quiet --disable-pip-version-check "${PY_PACKAGES[@]}" >&2 ||
        die "pip could not install ${PY_PACKAGES[*]} (its message is above); check that PyPI is reachable"
    echo "$want" >"$venv.tmp/CAIAC_PACKAGES"
    rm -rf "$venv" && mv "$venv.tmp" "$venv"
    # venvs hard-code their own path in scripts; we only ever call bin/python, which resolves.
}

install_mujoco
case "$TORCH_MODE" in
cpu) install_libtorch_cpu ;;
cuda) install_libtorch_cuda ;;
*) die "CAIAC_TORCH must be 'cpu' or 'cuda', not '$TORCH_MODE'" ;;
esac
install_kitchen_assets
install_venv

# The cargo configuration is committed and points at .native/libtorch; CUDA mode overrides
# LIBTORCH through the environment (see README).
say "ready: .native/mujoco/lib, .native/libtorch$([ "$TORCH_MODE" = cuda ] && echo -cuda), .native/kitchen_franka, .native/venv"
