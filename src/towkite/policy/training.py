"""Deep-learning approximation of the robust NMPC (paper §III, eq. (4)–(7); §VI-B).

A torch MLP with L hidden layers of M tanh neurons and a linear output, trained on standardised
inputs and outputs with the mean squared error of eq. (7), Adam, mini-batches and early stopping on the
validation loss (the best weights are restored). Training runs in float64 so that the exported
``weights.json`` reproduces the torch model to rounding.

Artifacts of :func:`train_and_save`, in the model's directory:

* ``model.pt``     — ``{"format", "n_in", "layers", "width", "features", "wrap_psi", "u_max", "state_dict"}``,
  loaded by :func:`load_model` with ``torch.load(..., weights_only=True)``;
* ``weights.json`` — the ``towkite-mlp-1`` contract of :mod:`towkite.policy.network` (read by the controller
  and the C generator);
* ``metrics.json`` — train/validation MSE [u²] and max abs error [u] of the clipped output, sizes, epochs;
* ``loss.png``     — the scaled training and validation loss per epoch.

Every file is written to a temporary name in the same directory and moved into place with ``os.replace``.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from towkite.artifacts import replace_atomic
from towkite.integrity import SUMS_NAME, check_sums, sealed_json_text, sums_text
from towkite.pinning import unpinned
from towkite.policy.dataset import WRAP_PSI, Pairs, build_pairs, pool_pairs, split_by_run
from towkite.policy.network import WEIGHTS_FORMAT, feature_columns, make_weights
from towkite.sim.draws import SEED_MAX

LOG = logging.getLogger(__name__)

#: Value of the ``format`` key of model.pt.
MODEL_FORMAT = WEIGHTS_FORMAT

_DTYPE = torch.float64


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training (config ``train:`` merged with the ``models.<name>`` overrides); all required.

    Attributes
    ----------
    layers : int
        Hidden layers L >= 1 (paper: 6).
    width : int
        Neurons per hidden layer M >= 1 (paper: 10).
    features : str
        ``"x3"`` = [θ̂, φ̂, ψ̂] (paper) or ``"x3u"`` = the same plus u_prev.
    lr : float
        Adam learning rate > 0.
    batch_size : int
        Mini-batch size >= 1.
    max_epochs : int
        Upper bound on the epochs >= 1.
    patience : int
        Epochs without a new best validation loss before stopping >= 1.
    val_fraction : float
        Fraction of the runs held out for validation, in (0, 1).
    seed : int
        Seed of the split, the initial weights and the batch order.
    u_max : float
        Input bound for the clipped output > 0 (config ``kite.u_max``).
    """

    layers: int
    width: int
    features: str
    lr: float
    batch_size: int
    max_epochs: int
    patience: int
    val_fraction: float
    seed: int
    u_max: float

    def __post_init__(self) -> None:
        feature_columns(self.features)
        for name in ("layers", "width", "batch_size", "max_epochs", "patience"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"train.{name} must be an integer >= 1, got {value!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed <= SEED_MAX:
            raise ValueError(f"train.seed = {self.seed!r} must be an integer in [0, {SEED_MAX}] (torch's manual_seed "
                             "takes no more)")
        if not (isinstance(self.lr, (int, float)) and self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"train.lr must be a positive number, got {self.lr!r}")
        if not (isinstance(self.val_fraction, (int, float)) and 0.0 < self.val_fraction < 1.0):
            raise ValueError(f"train.val_fraction must be a number in (0, 1), got {self.val_fraction!r}")
        if not (isinstance(self.u_max, (int, float)) and self.u_max > 0):
            raise ValueError(f"u_max must be a positive number, got {self.u_max!r}")

    @classmethod
    def from_mapping(cls, settings: Mapping[str, Any]) -> "TrainConfig":
        """Build from a config mapping; unknown or missing keys raise ``ValueError`` (``campaign`` and ``init``,
        the model's data and starting point, are ignored)."""
        known = {f.name for f in fields(cls)}
        extra = set(settings) - known - {"campaign", "init"}
        if extra:
            raise ValueError(f"unknown training settings {sorted(extra)}; known: {sorted(known)}")
        missing = known - set(settings)
        if missing:
            raise ValueError(f"missing training settings {sorted(missing)}: set them under train: (or the model's "
                             "entry in models:) of the config; u_max comes from kite.u_max")
        return cls(**{k: v for k, v in settings.items() if k in known})


class MLP(torch.nn.Module):
    """``N(x) = f_{L+1} ∘ g_L ∘ f_L ∘ … ∘ g_1 ∘ f_1((x − μ_x)/σ_x) · σ_u + μ_u`` (eq. (4)–(5)), g = tanh.

    Parameters
    ----------
    n_in : int
        Input width (3 or 4).
    layers, width : int
        L hidden layers of M neurons.
    features : sequence of str
        Input column names (stored with the model).
    u_max : float
        Bound of :meth:`predict`.

    Notes
    -----
    The scalings are buffers, so they travel with the ``state_dict``.
    """

    def __init__(self, n_in: int, layers: int, width: int, features: tuple[str, ...], u_max: float) -> None:
        super().__init__()
        if len(features) != n_in:
            raise ValueError(f"{n_in} inputs but features {list(features)}")
        self.features = tuple(features)
        self.u_max = float(u_max)
        self.layers = int(layers)
        self.width = int(width)
        dims = [n_in] + [width] * layers
        self.hidden = torch.nn.ModuleList(torch.nn.Linear(a, b, dtype=_DTYPE) for a, b in zip(dims[:-1], dims[1:]))
        self.out = torch.nn.Linear(width, 1, dtype=_DTYPE)
        self.register_buffer("input_mean", torch.zeros(n_in, dtype=_DTYPE))
        self.register_buffer("input_std", torch.ones(n_in, dtype=_DTYPE))
        self.register_buffer("output_mean", torch.zeros((), dtype=_DTYPE))
        self.register_buffer("output_std", torch.ones((), dtype=_DTYPE))

    @property
    def n_in(self) -> int:
        """Input width."""
        return len(self.features)

    def set_scaling(self, x: np.ndarray, u: np.ndarray) -> None:
        """Standardisation from training data ``x`` (n, n_in) and ``u`` (n,); a zero spread becomes 1."""
        x_std = x.std(axis=0)
        u_std = float(u.std())
        self.input_mean.copy_(torch.as_tensor(x.mean(axis=0)))
        self.input_std.copy_(torch.as_tensor(np.where(x_std > 1e-12, x_std, 1.0)))
        self.output_mean.fill_(float(u.mean()))
        self.output_std.fill_(u_std if u_std > 1e-12 else 1.0)

    def scale_x(self, x: torch.Tensor) -> torch.Tensor:
        """Standardised inputs, shape (n, n_in)."""
        return (x - self.input_mean) / self.input_std

    def scale_u(self, u: torch.Tensor) -> torch.Tensor:
        """Standardised targets, shape (n,)."""
        return (u - self.output_mean) / self.output_std

    def forward_scaled(self, z: torch.Tensor) -> torch.Tensor:
        """Standardised output, shape (n,), of standardised inputs ``z``, shape (n, n_in)."""
        for layer in self.hidden:
            z = torch.tanh(layer(z))
        return self.out(z).squeeze(-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Unclipped network output u [-], shape (n,), of raw features ``x``, shape (n, n_in)."""
        return self.forward_scaled(self.scale_x(x)) * self.output_std + self.output_mean

    @torch.no_grad()
    def predict(self, x: np.ndarray) -> np.ndarray:
        """Clipped output ``clip(N(x), -u_max, u_max)``, shape (n,), of features ``x``, shape (n, n_in)."""
        out = self.forward(torch.as_tensor(np.asarray(x, dtype=np.float64)))
        return np.clip(out.numpy(), -self.u_max, self.u_max)


@dataclass
class TrainResult:
    """Outcome of :func:`train_model`.

    Attributes
    ----------
    model : MLP
        With the weights of the best validation epoch.
    train_loss, val_loss : list of float
        Scaled MSE per epoch (training: mean over the epoch's mini-batches).
    best_epoch : int
        1-based epoch of the restored weights.
    metrics : dict
        The content of metrics.json.
    """

    model: MLP
    train_loss: list[float]
    val_loss: list[float]
    best_epoch: int
    metrics: dict = field(default_factory=dict)


class ScaledLossGradient:
    """The scaled mean squared error of eq. (7) on a mini-batch and its gradient, without autograd.

    Parameters
    ----------
    model : MLP
        The network whose parameters are differentiated; they are read at every call (the optimiser's
        in-place updates are seen).

    Notes
    -----
    The backward pass is written out with the kernels and the operand order that torch's autograd uses for
    these operations (``linear`` = ``addmm(b, a, Wᵀ)``: dW = gᵀ a, db = Σ_rows g, da = g W; ``tanh``:
    ``tanh_backward(g, a)``; the mean of the square: (2 d)·(1/n)), so the loss and the gradients equal
    ``loss.backward()``'s bit for bit (tested) and the training its weights. At this size a training step is
    interpreter and dispatch overhead, most of it the autograd graph: written out, an epoch takes 0.6 of the
    time (docs/measurements.md#2026-12-24-training-without-autograd-two-reproductions).
    """

    def __init__(self, model: MLP) -> None:
        layers = [*model.hidden, model.out]
        self._weights = [layer.weight for layer in layers]
        self._weights_t = [layer.weight.t() for layer in layers]  # views: they follow the in-place updates
        self._biases = [layer.bias for layer in layers]

    @torch.no_grad()
    def __call__(self, z: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Loss and gradient at standardised inputs ``z`` (n, n_in) and targets ``y`` (n,).

        Returns
        -------
        loss : torch.Tensor
            ``mean((N_s(z) - y)^2)``, a 0-d tensor.
        gradients : list of torch.Tensor
            d loss / d p for every p of ``model.parameters()``, in that order and with its shape.
        """
        last = len(self._weights) - 1
        acts = [z]
        for k in range(last):
            acts.append(torch.tanh(torch.addmm(self._biases[k], acts[-1], self._weights_t[k])))
        d = torch.addmm(self._biases[last], acts[-1], self._weights_t[last]).squeeze(-1) - y
        loss = torch.mean(d**2)
        g = ((2.0 * d) * (1.0 / d.numel())).unsqueeze(-1)  # mean's 1/n times pow's 2 d, as autograd multiplies
        grads: list[torch.Tensor] = [d] * (2 * last + 2)  # placeholders, each overwritten below
        for k in range(last, -1, -1):
            if k < last:
                g = _TANH_BACKWARD(g, acts[k + 1])
            grads[2 * k], grads[2 * k + 1] = torch.mm(g.t(), acts[k]), g.sum(0)
            if k > 0:
                g = torch.mm(g, self._weights[k])
        return loss, grads


_TANH_BACKWARD = torch.ops.aten.tanh_backward.default


def _errors(model: MLP, pairs: Pairs) -> tuple[float, float]:
    err = model.predict(pairs.x) - pairs.u
    return float(np.mean(err**2)), float(np.max(np.abs(err)))


def train_model(pairs: Pairs, cfg: TrainConfig,
                progress: Callable[[int, float, float], None] | None = None, init: MLP | None = None) -> TrainResult:
    """Fit an :class:`MLP` to ``pairs`` with a split by run and early stopping.

    Parameters
    ----------
    pairs : Pairs
        Features of ``cfg.features`` and targets.
    cfg : TrainConfig
        Settings.
    progress : callable, optional
        Called as ``progress(epoch, train_loss, val_loss)`` after every epoch.
    init : MLP, optional
        Start from this network (its weights and its input/output scalings, which are kept), e.g. the previous
        step of data aggregation; it must have the architecture and features of ``cfg``. Without it the weights
        are seeded and the scalings come from the training pairs.

    Returns
    -------
    TrainResult
        Deterministic for a given ``pairs`` and ``cfg`` (torch deterministic algorithms, seeded RNGs).
    """
    off_pin = unpinned(torch_loaded=True)
    if off_pin:  # the rule refuses (towkite.pinning.require_pinned); a direct call trains, processor-dependent
        LOG.warning("training off the pinned processor paths (%s): the network's bits depend on this processor; "
                    "run it through the Snakefile, which pins them (towkite.pinning)", "; ".join(off_pin))
    if pairs.features != cfg.features:
        raise ValueError(f"pairs have features {pairs.features!r} but the config asks for {cfg.features!r}")
    train_mask, val_mask = split_by_run(pairs.group, cfg.val_fraction, cfg.seed)
    tr, va = pairs.subset(train_mask), pairs.subset(val_mask)

    was_deterministic = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        torch.manual_seed(cfg.seed)
        gen = torch.Generator().manual_seed(cfg.seed)
        model = MLP(pairs.x.shape[1], cfg.layers, cfg.width, pairs.columns, cfg.u_max)
        if init is None:
            model.set_scaling(tr.x, tr.u)
        else:
            if (init.features, init.layers, init.width) != (model.features, model.layers, model.width):
                raise ValueError(f"the initial network has features {list(init.features)}, {init.layers} x "
                                 f"{init.width}; this model needs {list(model.features)}, {cfg.layers} x {cfg.width}")
            model.load_state_dict(init.state_dict())
        with torch.no_grad():
            z_tr = model.scale_x(torch.as_tensor(tr.x))
            y_tr = model.scale_u(torch.as_tensor(tr.u))
            z_va = model.scale_x(torch.as_tensor(va.x))
            y_va = model.scale_u(torch.as_tensor(va.u))
        params, loss_gradient = list(model.parameters()), ScaledLossGradient(model)
        opt = torch.optim.Adam(params, lr=cfg.lr, fused=True)  # one kernel per step: ~2x faster on CPU
        n = len(y_tr)
        best, best_epoch, best_state, wait = math.inf, 0, copy.deepcopy(model.state_dict()), 0
        train_hist: list[float] = []
        val_hist: list[float] = []
        for epoch in range(1, cfg.max_epochs + 1):
            model.train()
            perm = torch.randperm(n, generator=gen)
            z_ep, y_ep = z_tr[perm], y_tr[perm]  # the epoch's order once; its batches are slices (no copies)
            losses = []
            for start in range(0, n, cfg.batch_size):
                loss, grads = loss_gradient(z_ep[start : start + cfg.batch_size],
                                            y_ep[start : start + cfg.batch_size])  # eq. (7), scaled
                for param, grad in zip(params, grads, strict=True):
                    param.grad = grad
                opt.step()
                losses.append(loss)
            total = 0.0  # summed as before, batch by batch, after the epoch (no .item() between steps)
            for start, batch_loss in zip(range(0, n, cfg.batch_size), losses):
                total += batch_loss.item() * (min(n, start + cfg.batch_size) - start)
            model.eval()
            with torch.no_grad():
                val = float(torch.mean((model.forward_scaled(z_va) - y_va) ** 2))
            train_hist.append(total / n)
            val_hist.append(val)
            if progress is not None:
                progress(epoch, total / n, val)
            if val < best:
                best, best_epoch, wait = val, epoch, 0
                best_state = copy.deepcopy(model.state_dict())
            else:
                wait += 1
                if wait >= cfg.patience:
                    break
        model.load_state_dict(best_state)
        model.eval()
    finally:
        torch.use_deterministic_algorithms(was_deterministic)

    train_mse, train_max = _errors(model, tr)
    val_mse, val_max = _errors(model, va)
    metrics = {
        "train_mse_u2": train_mse,
        "val_mse_u2": val_mse,
        "train_max_abs_error": train_max,
        "val_max_abs_error": val_max,
        "val_loss_scaled": best,
        "n_train": int(len(tr.u)),
        "n_val": int(len(va.u)),
        "n_train_runs": int(len(np.unique(tr.group))),
        "n_val_runs": int(len(np.unique(va.group))),
        "n_excluded_failed": int(pairs.n_excluded_failed),
        "epochs": len(val_hist),
        "best_epoch": best_epoch,
        "stopped_early": len(val_hist) < cfg.max_epochs,
        "features": cfg.features,
        "feature_columns": list(pairs.columns),
        "initialised_from": None,  # train_and_save records the starting network
        "config": asdict(cfg),
    }
    return TrainResult(model, train_hist, val_hist, best_epoch, metrics)


# -- export / load ---------------------------------------------------------------------------------
def model_state(model: MLP) -> dict:
    """The object stored in model.pt (plain containers and tensors, ``weights_only``-loadable)."""
    return {
        "format": MODEL_FORMAT,
        "n_in": model.n_in,
        "layers": model.layers,
        "width": model.width,
        "features": list(model.features),
        "wrap_psi": WRAP_PSI,
        "u_max": model.u_max,
        "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
    }


def export_weights(model: MLP) -> dict:
    """The weights.json content (``towkite-mlp-1``, :mod:`towkite.policy.network`) of ``model``."""
    layers = [(layer.weight.detach(), layer.bias.detach()) for layer in [*model.hidden, model.out]]
    return make_weights(model.features, WRAP_PSI, model.input_mean, model.input_std, float(model.output_mean),
                        float(model.output_std), model.u_max, layers)


def _retrain_hint(path: Path) -> str:
    return f"retrain with `snakemake --cores 1 --force {path}`"


def _short(err: Exception) -> str:
    """A one-line reason from a torch.load error (whose messages run over many lines)."""
    text = str(err)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    line = " ".join(lines[:2]) or ("empty or truncated file" if isinstance(err, EOFError) else "no detail")
    return f"{type(err).__name__}: {line[:300]}"


def load_model(path: str | Path) -> MLP:
    """Rebuild an :class:`MLP` from a model.pt.

    Raises
    ------
    ValueError
        If the file is unreadable, not a torch file, not a ``towkite-mlp-1`` state, or its tensors do not
        fit the stored architecture; the message names the file.
    """
    path = Path(path)
    check_sums(path, _retrain_hint(path))  # against the SHA256SUMS beside it, when there is one
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types (UnpicklingError, RuntimeError, EOFError, ...)
        raise ValueError(f"{path}: not a towkite model state ({_short(err)}); {_retrain_hint(path)}") from None
    try:
        if not isinstance(state, dict) or state.get("format") != MODEL_FORMAT:
            got = state.get("format") if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"format is {got!r}, expected {MODEL_FORMAT!r}")
        model = MLP(int(state["n_in"]), int(state["layers"]), int(state["width"]),
                    tuple(state["features"]), float(state["u_max"]))
        model.load_state_dict(state["state_dict"], strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{path}: not a towkite model state ({_short(err)}); {_retrain_hint(path)}") from None
    model.eval()
    return model


def _write_json(obj: Any, checksum: bool = False) -> Callable[[Path], None]:
    # weights.json is written without a checksum field: its bytes are the network's identity (its SHA-256)
    text = sealed_json_text(obj, indent=1) if checksum else json.dumps(obj, indent=1) + "\n"

    def write(tmp: Path) -> None:
        tmp.write_text(text, encoding="utf-8")

    return write


def _save_torch(obj: Any) -> Callable[[Path], None]:
    def write(tmp: Path) -> None:
        with tmp.open("wb") as handle:  # a file object, not a name: the archive inside is then called "archive",
            torch.save(obj, handle)  # not after the temporary file, and the same model gives the same bytes

    return write


def plot_loss(result: TrainResult, title: str = ""):
    """Figure of the scaled training/validation loss per epoch (log scale), best epoch marked."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 3.6), layout="constrained")
    ax = fig.add_subplot()
    epochs = np.arange(1, len(result.val_loss) + 1)
    ax.semilogy(epochs, result.train_loss, label="training (mean over mini-batches)")
    ax.semilogy(epochs, result.val_loss, label="validation")
    ax.axvline(result.best_epoch, color="0.5", ls="--", lw=0.8, label=f"best epoch {result.best_epoch}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE of standardised u, eq. (7)")
    ax.set_title(title)
    ax.legend()
    return fig


def save_artifacts(result: TrainResult, out_dir: str | Path) -> dict[str, Path]:
    """Write model.pt, weights.json, metrics.json, loss.png and SHA256SUMS into ``out_dir`` (atomically each).

    ``SHA256SUMS`` (:func:`towkite.integrity.sums_text`) lists the SHA-256 of model.pt and weights.json, whose bytes
    carry no checksum of their own; it is written after them, so that a crash in between leaves a mismatch (an
    error), never a damaged file that passes.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / name for name in ("model.pt", "weights.json", "metrics.json", "loss.png", SUMS_NAME)}
    replace_atomic(paths["model.pt"], _save_torch(model_state(result.model)))
    replace_atomic(paths["weights.json"], _write_json(export_weights(result.model)))
    text = sums_text([paths["model.pt"], paths["weights.json"]])
    replace_atomic(paths[SUMS_NAME], lambda tmp: tmp.write_text(text, encoding="utf-8"))
    replace_atomic(paths["metrics.json"], _write_json(result.metrics, checksum=True))
    fig = plot_loss(result, title=f"{out.name}: {result.metrics.get('features', '')}, "
                               f"val MSE {result.metrics.get('val_mse_u2', float('nan')):.3g} u²")
    replace_atomic(paths["loss.png"], lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    return paths


def train_and_save(frames: pd.DataFrame | list[pd.DataFrame], cfg: TrainConfig, out_dir: str | Path,
                   log_every: int = 50, init: str | Path | None = None) -> dict:
    """Campaign tables → pairs → trained network → artifacts in ``out_dir``.

    Parameters
    ----------
    frames : pandas.DataFrame or list of them
        Campaign rows (the data contract in docs/design.md), one table or several (their pairs are pooled;
        a labelled table contributes its labels, :func:`towkite.policy.dataset.build_pairs`).
    cfg : TrainConfig
        Settings.
    out_dir : str or pathlib.Path
        The model's directory (created).
    log_every : int
        Log the losses every this many epochs (to the ``towkite.policy.training`` logger).
    init : path, optional
        The model.pt of the network to start from (:func:`train_model`'s ``init``).

    Returns
    -------
    dict
        The metrics written to metrics.json.
    """
    pairs = pool_pairs([build_pairs(frame, cfg.features) for frame in
                        ([frames] if isinstance(frames, pd.DataFrame) else frames)])
    LOG.info("pairs: %d (%d runs), features %s, excluded failed solves: %d",
             len(pairs.u), len(np.unique(pairs.group)), list(pairs.columns), pairs.n_excluded_failed)

    def progress(epoch: int, tr: float, va: float) -> None:
        if epoch == 1 or epoch % log_every == 0:
            LOG.info("epoch %5d  train %.4e  val %.4e", epoch, tr, va)

    result = train_model(pairs, cfg, progress, None if init is None else load_model(init))
    if init is not None:  # which network it started from, by content
        result.metrics["initialised_from"] = {"file": Path(init).name, "model": Path(init).parent.name,
                                              "sha256": hashlib.sha256(Path(init).read_bytes()).hexdigest()}
    LOG.info("best epoch %d of %d; metrics %s", result.best_epoch, len(result.val_loss),
             {k: v for k, v in result.metrics.items() if k != "config"})
    save_artifacts(result, out_dir)
    return result.metrics
