"""Restricted unpicklers for the old files of the hand_dapg repository (untrusted input).

Only the classes these files need are resolved; anything else is refused. The DAPG policies are
pickled ``mjrl`` objects holding torch 0.4-era ``Linear`` layers: ``mjrl`` and the old torch
module classes are replaced by inert stand-ins that only keep their attributes, tensors are
rebuilt by torch's own rebuild functions, and nested storages go through
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from modem.errors import ModemUserError


class _Record:
    """Stand-in for a pickled class: keeps its state, runs no code of the original."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._args = args

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, dict):
            self.__dict__.update(state)
        else:
            self._state = state


class _Placeholder:
    """Stand-in for functions/objects referenced by old pickles but never needed."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __call__(self, *args: Any, **kwargs: Any) -> _Placeholder:
        return self


def _restricted_getattr(obj: Any, name: str) -> Any:
    if isinstance(obj, _Placeholder):
        return _Placeholder(f"{obj.name}.{name}")
    raise pickle.UnpicklingError(f"getattr on {type(obj).__name__} is not allowed")


def _load_storage_bytes(data: bytes) -> Any:
    import torch

    return torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")


def _numpy_globals() -> dict[tuple[str, str], Any]:
    from numpy._core import multiarray

    out: dict[tuple[str, str], Any] = {}
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        out[(module, "_reconstruct")] = multiarray._reconstruct
        out[(module, "scalar")] = multiarray.scalar
    out[("numpy", "ndarray")] = np.ndarray
    out[("numpy", "dtype")] = np.dtype
    return out


class _Unpickler(pickle.Unpickler):
    def __init__(self, file: Any, allowed: dict[tuple[str, str], Any]) -> None:
        super().__init__(file)
        self._allowed = allowed

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(
                f"refusing to load {module}.{name}: not a class this file type may contain"
            ) from None


def _policy_globals() -> dict[tuple[str, str], Any]:
    import collections

    import torch

    allowed = _numpy_globals()
    records = [
        ("mjrl.policies.gaussian_mlp", "MLP"),
        ("mjrl.utils.fc_network", "FCNetwork"),
        ("torch.nn.modules.linear", "Linear"),
        ("torch.nn.modules.container", "ModuleList"),
    ]
    for key in records:
        allowed[key] = type(key[1], (_Record,), {})
    allowed[("collections", "OrderedDict")] = collections.OrderedDict
    allowed[("torch._utils", "_rebuild_tensor_v2")] = torch._utils._rebuild_tensor_v2
    allowed[("torch._utils", "_rebuild_parameter")] = torch._utils._rebuild_parameter
    allowed[("torch.storage", "_load_from_bytes")] = _load_storage_bytes
    allowed[("torch.nn.backends.thnn", "_get_thnn_function_backend")] = _Placeholder("thnn")
    allowed[("torch._C", "_VariableFunctions")] = _Placeholder("_VariableFunctions")
    allowed[("builtins", "getattr")] = _restricted_getattr
    return allowed


def _open(path: Path, what: str) -> bytes:
    path = Path(path)
    if not path.is_file():
        raise ModemUserError(f"{what} not found: {path}")
    return path.read_bytes()


def load_human_demos(path: str | Path) -> list[dict[str, Any]]:
    """The hand_dapg human demonstrations: a list of dicts of numpy arrays."""
    data = _open(Path(path), "human demonstrations file")
    try:
        demos = _Unpickler(io.BytesIO(data), _numpy_globals()).load()
    except (pickle.UnpicklingError, EOFError, ValueError) as exc:
        raise ModemUserError(f"{path}: not a hand_dapg demonstrations pickle ({exc})") from None
    if not isinstance(demos, list) or not all(
        isinstance(d, dict) and {"observations", "actions", "init_state_dict"} <= set(d)
        for d in demos
    ):
        raise ModemUserError(
            f"{path}: expected a list of dicts with observations, actions, init_state_dict"
        )
    return demos


class DapgPolicy:
    """A DAPG expert policy (mjrl Gaussian MLP) as plain numpy: ``act(obs)`` is the mean action.

    Forward pass as mjrl's FCNetwork: normalise the input with (in_shift, in_scale), tanh hidden
    layers, linear output, de-normalise with (out_shift, out_scale).
    """

    def __init__(
        self,
        weights: list[tuple[np.ndarray, np.ndarray]],
        in_shift: np.ndarray,
        in_scale: np.ndarray,
        out_shift: np.ndarray,
        out_scale: np.ndarray,
        log_std: np.ndarray,
    ) -> None:
        self.weights = weights
        self.in_shift, self.in_scale = in_shift, in_scale
        self.out_shift, self.out_scale = out_shift, out_scale
        self.log_std = log_std
        self.obs_dim = int(weights[0][0].shape[1])
        self.act_dim = int(weights[-1][0].shape[0])

    def act(self, obs: np.ndarray, noise: np.random.Generator | None = None) -> np.ndarray:
        x = (np.asarray(obs, dtype=np.float64) - self.in_shift) / (self.in_scale + 1e-8)
        for i, (w, b) in enumerate(self.weights):
            x = x @ w.T + b
            if i < len(self.weights) - 1:
                x = np.tanh(x)
        mean = x * self.out_scale + self.out_shift
        if noise is not None:
            mean = mean + np.exp(self.log_std) * noise.standard_normal(mean.shape)
        return mean


def load_dapg_policy(path: str | Path) -> DapgPolicy:
    """Load a hand_dapg ``<task>-v0.pickle`` expert policy without ``mjrl``."""
    data = _open(Path(path), "DAPG policy file")
    try:
        policy = _Unpickler(io.BytesIO(data), _policy_globals()).load()
        model = policy.model
        layers = model._modules["fc_layers"]._modules
        weights = []
        for key in sorted(layers, key=int):
            params = layers[key]._parameters
            weights.append((params["weight"].detach().numpy(), params["bias"].detach().numpy()))
        name = getattr(model.nonlinearity, "name", "")
        if not name.endswith("tanh"):
            raise ModemUserError(f"{path}: unsupported nonlinearity {name!r} (expected tanh)")
        as_np = lambda t: t.detach().numpy().astype(np.float64)  # noqa: E731
        return DapgPolicy(
            weights,
            as_np(model.in_shift),
            as_np(model.in_scale),
            as_np(model.out_shift),
            as_np(model.out_scale),
            as_np(policy.log_std),
        )
    except (pickle.UnpicklingError, EOFError, AttributeError, KeyError, ValueError) as exc:
        raise ModemUserError(f"{path}: not a hand_dapg DAPG policy pickle ({exc})") from None
