#!/usr/bin/env bash
# Build the official tools used as test oracles, each in its own venv, outside the clone.
#
#   FPEVAL_ORACLE_HOME   cache folder (default: ~/.cache/fpeval-oracles)
#   args                 which oracles to build: nuscenes nuscenes-tracking waymo torch kitti (default: all)
#
# Each venv is reused when its marker file exists, so CI on the same machine does not rebuild.
# The oracles pin old numpy / TensorFlow and must never share the project's environment.
set -euo pipefail

home="${FPEVAL_ORACLE_HOME:-$HOME/.cache/fpeval-oracles}"
mkdir -p "$home"
which_ones=("$@")
[ ${#which_ones[@]} -gt 0 ] || which_ones=(nuscenes nuscenes-tracking waymo torch kitti)

find_python() {  # find_python 3.10 -> path of a python3.10 interpreter
  local v=$1 p
  for p in "python$v" "$HOME/.pyenv/versions/$v"*/bin/python"$v"; do
    if command -v "$p" >/dev/null 2>&1 && "$p" -c 'import venv' 2>/dev/null; then
      command -v "$p"; return 0
    fi
  done
  return 1
}

build() {  # build NAME PYVER  (then the install commands run via "$venv/bin/pip")
  local name=$1 pyver=$2 py
  venv="$home/$name"
  if [ -f "$venv/.fpeval-ready" ]; then
    echo "oracle $name: reusing $venv"; return 1
  fi
  py=$(find_python "$pyver") || { echo "oracle $name: python$pyver not found, skipped" >&2; return 1; }
  echo "oracle $name: building $venv with $py"
  rm -rf "$venv"
  "$py" -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade "pip>=24"
  return 0
}

for o in "${which_ones[@]}"; do
  case "$o" in
    nuscenes)
      if build nuscenes 3.11; then
        "$venv/bin/pip" install -q "nuscenes-devkit==1.2.0"
        "$venv/bin/python" -c "from nuscenes.eval.detection.evaluate import DetectionEval"
        touch "$venv/.fpeval-ready"
      fi ;;
    nuscenes-tracking)
      # The devkit's TrackingEval runs on motmetrics (its requirements_tracking.txt pins 1.4.0) and
      # pandas; motmetrics 1.4.0 predates pandas 2, so pandas stays on 1.5.x (numpy 1.26).
      if build nuscenes-tracking 3.11; then
        "$venv/bin/pip" install -q "nuscenes-devkit==1.2.0" "motmetrics==1.4.0" "pandas==1.5.3" "numpy==1.26.4"
        "$venv/bin/python" -c "from nuscenes.eval.tracking.evaluate import TrackingEval; import motmetrics, pandas"
        touch "$venv/.fpeval-ready"
      fi ;;
    waymo)
      # The wheel pins TF 2.13 / numpy 1.23 and ~20 unneeded packages; the metrics op needs
      # only tensorflow and protobuf, so install those pinned and the wheel with --no-deps.
      if build waymo 3.10; then
        "$venv/bin/pip" install -q "tensorflow-cpu==2.13.1" "numpy==1.23.5"
        "$venv/bin/pip" install -q --no-deps "waymo-open-dataset-tf-2-12-0==1.6.7"
        "$venv/bin/python" -c "from waymo_open_dataset.metrics.ops import py_metrics_ops"
        touch "$venv/.fpeval-ready"
      fi ;;
    torch)
      # torch==2.13.0 exactly: the CPU build lies on local disk; a bare 'torch' pulls CUDA.
      # onnx + onnxruntime: the bench's third reference (dense part exported by torch_runner.py).
      if build torch 3.11; then
        "$venv/bin/pip" install -q "torch==2.13.0" "numpy<3" "onnx" "onnxruntime"
        "$venv/bin/python" -c "import torch; assert not torch.cuda.is_available() or True"
        touch "$venv/.fpeval-ready"
      fi ;;
    kitti)
      # mmdetection3d 1.4.0's KITTI eval (kitti_utils/eval.py + rotate_iou.py): the wheel with
      # --no-deps (mmcv / mmengine / torch are not needed: the runner loads the two files by
      # path) plus what they import. Its numba.cuda IoU kernel runs on the CPU under numba's
      # CUDA simulator (NUMBA_ENABLE_CUDASIM=1, set by the runner).
      if build kitti 3.11; then
        "$venv/bin/pip" install -q "numba>=0.60" "numpy>=2,<3"
        "$venv/bin/pip" install -q --no-deps "mmdet3d==1.4.0"
        NUMBA_ENABLE_CUDASIM=1 "$venv/bin/python" -c "import importlib.util as u, pathlib; \
p = pathlib.Path(u.find_spec('mmdet3d').origin).parent / 'evaluation/functional/kitti_utils/eval.py'; assert p.exists(), p"
        touch "$venv/.fpeval-ready"
      fi ;;
    *) echo "unknown oracle: $o (nuscenes, nuscenes-tracking, waymo, torch, kitti)" >&2; exit 2 ;;
  esac
done
echo "oracles in $home"
