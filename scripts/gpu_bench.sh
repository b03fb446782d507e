#!/usr/bin/env bash
# The benchmark on a real NVIDIA GPU (x86-64 Linux with the NVIDIA driver, onnxruntime and
# PyTorch installed, no network): stepp's wgpu backbone on Vulkan and ONNX Runtime (CUDA
# provider when that onnxruntime has it) interleaved in one `stepp bench` run (with, at
# every size, two frames batched through the backbone against two in turn, per backend:
# the `batch of 2` lines and "batched" in bench.json, what decides `STEPP_BATCH`), then, where
# the adapter has cooperative matrices, the wgpu backbone with the coop kernels forced
# (tensor cores) against the tuned choice of the first run, then PyTorch CUDA fp16 (what
# the authors ran) on the same card. Results (JSON and logs) go to OUT_DIR
# (benches/results/gpu-DATE by default).
#
#   cargo build --release            # here, on x86-64
#   scripts/gpu_bench.sh [OUT_DIR]   # there, from the repository root
#
# The Vulkan loader may be missing on such a machine: put libvulkan1's .deb (and its
# friends) in .gl/ and they are unpacked first.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-benches/results/gpu-$(date -u +%Y-%m-%d)}"
mkdir -p "$out"
if ! ldconfig -p | grep -q 'libvulkan.so.1'; then
  for f in .gl/*.deb; do [ -f "$f" ] && dpkg -x "$f" /; done
  ldconfig
fi
if [ -z "${VK_DRIVER_FILES:-}" ]; then
  for icd in /usr/share/vulkan/icd.d/nvidia_icd.json /etc/vulkan/icd.d/nvidia_icd.json \
             /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json; do
    if [ -f "$icd" ]; then export VK_DRIVER_FILES="$icd"; break; fi
  done
fi
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$out/gpu.txt" || true
target/release/stepp adapters | tee "$out/adapters.txt"
frames="${FRAMES:-10}"
target/release/stepp bench --seeded-weights --backends wgpu,onnx --sizes "${SIZES:-224,448,700}" \
  --batch-sizes "${SIZES:-224,448,700}" --precision f16,f32 --frames "$frames" --profile \
  --json "$out/bench.json" 2>&1 | tee "$out/bench.log"
if grep -q 'cooperative matrices: yes' "$out/adapters.txt"; then
  STEPP_MATMUL=coop STEPP_ATTENTION=coop target/release/stepp bench --seeded-weights --backends wgpu \
    --sizes "${SIZES:-224,448,700}" --precision f16 --frames "$frames" --profile --json "$out/bench-coop.json" 2>&1 \
    | tee "$out/bench-coop.log" || echo "the forced coop run failed (see bench-coop.log)"
else
  echo "no cooperative matrices on this adapter (stepp adapters): no coop run" | tee "$out/bench-coop.log"
fi
python3 scripts/torch_bench.py --sizes "${SIZES:-224,448,700}" --frames "$frames" --json "$out/torch.json" 2>&1 \
  | tee "$out/torch.log" || echo "PyTorch baseline failed (is torch with CUDA installed?)"
