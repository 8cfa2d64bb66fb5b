"""Backbone runtimes: the same timm feature module run by torch, ONNX Runtime or OpenVINO (CPU).

The ONNX model is exported from the running torch module at first use (never downloaded), cached under the
project's cache folder keyed by the backbone's settings and library versions, and checked once per runtime
against torch: every pixel's feature vector within COSINE_TOL in cosine, or the runtime is refused.
"""
from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import tempfile
import threading
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .errors import AnyOKPError

RUNTIMES: tuple[str, ...] = ("torch", "onnxruntime", "openvino")
#: CPU default order, fastest first (bench/perception_speed.py, effnet_lite0 on the 2-core dev machine under
#: load: ONNX Runtime 615 ms, OpenVINO f32 815 ms, torch channels_last 6304 ms in one run); CUDA uses torch.
CPU_PREFERENCE: tuple[str, ...] = ("onnxruntime", "openvino", "torch")
#: Largest allowed 1 - cosine between a runtime's and torch's feature vector at any pixel.
COSINE_TOL = 1e-4
CACHE_ENV = "ANYOKP_SERVO_CACHE"
_FORMAT = 1  # bump when the export recipe changes: old cached files are then ignored
_MODULES = {"onnxruntime": "onnxruntime", "openvino": "openvino"}


def cache_dir() -> Path:
    """The project's cache folder: $ANYOKP_SERVO_CACHE or ~/.cache/anyokp-servo (shared with robot/)."""
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "anyokp-servo").expanduser()


def installed_runtimes() -> tuple[str, ...]:
    """The runtimes whose Python package is importable here (torch always is)."""
    return tuple(r for r in RUNTIMES if r == "torch" or importlib.util.find_spec(_MODULES[r]) is not None)


def resolve_runtime(runtime: str | None, device: torch.device) -> str:
    """A runtime name for `runtime` on `device`: None/"auto" is the fastest installed on CPU and torch on CUDA."""
    if runtime is not None and (not isinstance(runtime, str) or runtime.strip().lower() not in RUNTIMES + ("auto",)):
        raise AnyOKPError(f"unknown runtime {runtime!r}: choose one of auto, {', '.join(RUNTIMES)}")
    name = "auto" if runtime is None else runtime.strip().lower()
    if name == "auto":
        if device.type != "cpu":
            return "torch"
        have = installed_runtimes()
        return next(r for r in CPU_PREFERENCE if r in have)
    if name != "torch":
        if device.type != "cpu":
            raise AnyOKPError(f"runtime {name} runs the backbone on the CPU, but the device is {device}: "
                              f"use --runtime torch on {device.type}, or --device cpu")
        if name not in installed_runtimes():
            raise AnyOKPError(f"runtime {name} is not installed: pip install 'anyokp-servo[runtimes]' "
                              f"(or pip install {name}), or use --runtime torch")
    return name


class Runtime:
    """Runs an exported feature module: (B, 3, S, S) normalised float32 CPU tensor -> (B, D, 64, 64) float32."""

    name = "base"

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        arr = x.detach().to("cpu", torch.float32).contiguous().numpy()
        return torch.from_numpy(np.concatenate([self._run(arr[i:i + 1]) for i in range(arr.shape[0])], axis=0))

    def run(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Every output of the graph (the features first, then e.g. the backbone's coarse map), batch by batch."""
        arr = x.detach().to("cpu", torch.float32).contiguous().numpy()
        per = [self._run_all(arr[i:i + 1]) for i in range(arr.shape[0])]
        if len(per) == 1:  # one image: its outputs as they are, no copy
            return [torch.from_numpy(a) for a in per[0]]
        return [torch.from_numpy(np.concatenate([p[k] for p in per], axis=0)) for k in range(len(per[0]))]

    def _run(self, arr: np.ndarray) -> np.ndarray:
        """The features of one (1, 3, S, S) input."""
        return self._run_all(arr)[0]

    def _run_all(self, arr: np.ndarray) -> list[np.ndarray]:
        raise NotImplementedError


class OnnxRuntimeRunner(Runtime):
    """ONNX Runtime's CPU execution provider, all graph optimisations, torch's thread count."""

    name = "onnxruntime"

    def __init__(self, path: Path, threads: int) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        # no busy-waiting between calls: the matching after the backbone needs both cores
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self._session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self._input = self._session.get_inputs()[0].name

    def _run_all(self, arr: np.ndarray) -> list[np.ndarray]:
        return self._session.run(None, {self._input: arr})


class OpenVinoRunner(Runtime):
    """OpenVINO on the CPU in float32 (its bf16 default on AMX/AVX-512 CPUs would break COSINE_TOL), latency hint."""

    name = "openvino"

    def __init__(self, path: Path, threads: int) -> None:
        import openvino as ov

        core = ov.Core()
        self._model = core.compile_model(str(path), "CPU", {
            "INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": threads})
        self._request = self._model.create_infer_request()
        self._outputs = len(self._model.outputs)
        self._lock = threading.Lock()  # one infer request: calls from several threads take turns

    def _run_all(self, arr: np.ndarray) -> list[np.ndarray]:
        with self._lock:
            self._request.infer({0: arr})
            # the request reuses its buffers: copy
            return [np.array(self._request.get_output_tensor(k).data, copy=True) for k in range(self._outputs)]


_RUNNERS: dict[str, type[Runtime]] = {"onnxruntime": OnnxRuntimeRunner, "openvino": OpenVinoRunner}


def export_key(settings: dict, input_size: int, outputs: int = 1) -> str:
    """A short hash of everything the exported graph depends on: backbone settings, input size, library versions,
    and the number of outputs (a graph that also gives the coarse map is another file)."""
    import timm

    spec = {"settings": settings, "input": input_size, "torch": torch.__version__, "timm": timm.__version__,
            "format": _FORMAT}
    if outputs != 1:
        spec["outputs"] = outputs
    blob = json.dumps(spec, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class _Features(torch.nn.Module):
    """The backbone's feature function as a module, so that the ONNX exporter can trace it."""

    def __init__(self, model: torch.nn.Module, fn: Callable[[torch.Tensor], torch.Tensor]) -> None:
        super().__init__()
        self.model = model
        self._fn = fn

    def forward(self, x: torch.Tensor):
        return self._fn(x)


#: Names of the exported graph's outputs, in order (the features, then the backbone's coarse map if it gives one).
OUTPUT_NAMES = ("features", "coarse")


def _first(out: torch.Tensor | tuple[torch.Tensor, ...]) -> torch.Tensor:
    return out[0] if isinstance(out, (tuple, list)) else out


def export_onnx(model: torch.nn.Module, fn: Callable[[torch.Tensor], torch.Tensor], input_size: int, path: Path,
                outputs: int = 1) -> Path:
    """Export fn (the backbone's normalised-input -> features function, or -> a tuple of `outputs` tensors with
    the features first) for a (1, 3, S, S) input to `path`, written atomically (a temporary file in the same
    folder, then a rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    example = torch.zeros(1, 3, input_size, input_size)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and tracer notes
            torch.onnx.export(_Features(model, fn).eval(), (example,), tmp, dynamo=False, opset_version=17,
                              input_names=["x"], output_names=list(OUTPUT_NAMES[:outputs]), do_constant_folding=True)
        os.replace(tmp, path)
    except AnyOKPError:
        raise
    except Exception as e:  # an operator the exporter cannot write, disk full: the runtime is unusable either way
        text = str(e).strip().splitlines()
        raise AnyOKPError(f"cannot export the backbone to ONNX ({type(e).__name__}: {text[0][:160] if text else ''}): "
                          f"use --runtime torch") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def min_cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    """The smallest per-pixel cosine between two (B, D, H, W) feature maps (pixels where both are zero count as 1)."""
    a, b = a.double(), b.double()
    dot = (a * b).sum(1)
    na, nb = a.norm(dim=1), b.norm(dim=1)
    cos = torch.where((na > 0) & (nb > 0), dot / (na * nb).clamp_min(1e-300), (na == nb).double())
    return float(cos.min())


def _check_input() -> torch.Tensor:
    """A fixed, image-like test input (smooth random colours, normalised range) for the torch comparison."""
    g = torch.Generator().manual_seed(0)
    return torch.rand(1, 3, 32, 32, generator=g) * 2.0 - 1.0


def build_runtime(name: str, backbone_name: str, model: torch.nn.Module, fn: Callable[[torch.Tensor], torch.Tensor],
                  settings: dict, input_size: int,
                  outputs: int = 1) -> Runtime:
    """The runner `name` for a backbone: export (or reuse the cached) ONNX file, load it, check it against torch.
    outputs: how many tensors fn returns (1: a tensor; more: a tuple, the features first)."""
    folder = cache_dir() / "runtimes"
    key = export_key(settings, input_size, outputs)
    path = folder / f"{backbone_name}-{key}.onnx"
    if not path.is_file():
        try:
            export_onnx(model, fn, input_size, path, outputs)
        except OSError as e:
            raise AnyOKPError(f"cannot write the exported backbone to '{folder}' ({e.strerror}): set {CACHE_ENV} "
                              f"to a writable folder, or use --runtime torch") from None
    threads = max(1, torch.get_num_threads())
    try:
        runner = _RUNNERS[name](path, threads)
    except Exception as e:  # a truncated or foreign file in the cache: export again once
        path.unlink(missing_ok=True)
        try:
            export_onnx(model, fn, input_size, path, outputs)
            runner = _RUNNERS[name](path, threads)
        except AnyOKPError:
            raise
        except Exception:
            raise AnyOKPError(f"{name} cannot load the exported backbone ({type(e).__name__}): use --runtime torch") from None
    _verify(runner, name, model, fn, input_size, path)
    return runner


def _verify(runner: Runtime, name: str, model: torch.nn.Module, fn, input_size: int, path: Path) -> None:
    """Compare the runner with torch on a fixed input once per file and runtime (the result is kept beside it)."""
    stamp = path.with_suffix(f".{name}.json")
    if stamp.is_file():
        try:
            if json.loads(stamp.read_text()).get("ok"):
                return
        except (OSError, ValueError):
            pass
    x = torch.nn.functional.interpolate(_check_input(), size=(input_size, input_size), mode="bilinear",
                                        align_corners=False)
    with torch.no_grad():
        ref = _first(fn(x)).float()
    got = runner(x)
    cos = min_cosine(ref, got) if got.shape == ref.shape else float("nan")
    if not cos >= 1.0 - COSINE_TOL:
        raise AnyOKPError(f"runtime {name} gives features {1 - cos:.2e} away from torch's in cosine (limit "
                          f"{COSINE_TOL:g}): use --runtime torch")
    from .fileio import atomic_write_json

    try:
        atomic_write_json(stamp, {"ok": True, "min_cosine": cos, "runtime": name})
    except OSError:
        pass  # a read-only cache still works: the check then runs again in the next process
