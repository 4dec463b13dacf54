"""The training loop (minibatch Adam, early stopping on a held-out part) and its progress hook."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from moe.networks import LEAKY_SLOPE, Mixture, ScaledMLP
from moe.scaling import Standardizer

LossFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
History = list[dict[str, float | int | None]]


@dataclass(frozen=True)
class EpochReport:
    """What the training loop reports after every epoch (to ``progress`` and to ``history_``).

    Attributes:
        stage: Which network is training, e.g. ``"snn"``, ``"classifier"``, ``"regressor 2/6"``,
            ``"coupled"``, ``"retrain softmax"``.
        epoch: 1-based epoch number.
        max_epochs: Epoch budget of this stage.
        train_loss: Mean training loss over the epoch's minibatches.
        val_loss: Loss on the held-out part.
        val_accuracy: Held-out accuracy (classifier only, else ``None``).
        best_epoch: Epoch whose weights are kept so far.
        done: True on the stage's last epoch (early stop or budget reached).
        lr: The learning rate of the epoch (see ``lr_schedule``).
    """

    stage: str
    epoch: int
    max_epochs: int
    train_loss: float
    val_loss: float
    val_accuracy: float | None
    best_epoch: int
    done: bool
    lr: float

    def record(self) -> dict[str, float | int | None]:
        """The per-epoch entry stored in ``history_``."""
        return {k: v for k, v in asdict(self).items() if k in _RECORD_FIELDS}


_RECORD_FIELDS = ("epoch", "train_loss", "val_loss", "val_accuracy")

ProgressFn = Callable[[EpochReport], None]


class TqdmProgress:
    """A progress callback drawing one tqdm bar per training stage (used when ``verbose``).

    The bar shows epochs against the stage's budget, the train and held-out loss, and the
    held-out accuracy for the classifier. It closes when the stage stops early. Stages that
    train at once (``joint_experts``) each keep their bar.
    """

    def __init__(self) -> None:
        self._bars: dict[str, tqdm] = {}

    def __call__(self, report: EpochReport) -> None:
        bar = self._bars.get(report.stage)
        if bar is None:
            bar = self._bars[report.stage] = tqdm(total=report.max_epochs, desc=report.stage,
                                                  unit="epoch")
        postfix = {"train": f"{report.train_loss:.4g}", "val": f"{report.val_loss:.4g}"}
        if report.val_accuracy is not None:
            postfix["acc"] = f"{report.val_accuracy:.3f}"
        bar.set_postfix(postfix, refresh=False)
        bar.update(1)
        if report.done:
            bar.close()
            del self._bars[report.stage]


def smooth_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SmoothL1 (Huber, delta = 1) averaged over all entries."""
    return nn.functional.smooth_l1_loss(pred, target, beta=1.0)


def cross_entropy(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy of logits ``(n, k)`` against integer labels ``(n,)``."""
    return nn.functional.cross_entropy(logits, labels)


def holdout_mask(
    n: int, fraction: float, rng: np.random.Generator, groups: np.ndarray | None = None
) -> np.ndarray:
    """Mark a random ``fraction`` of the samples (at least one, never all) as held out.

    With ``groups`` the split is stratified: every group of at least two samples keeps at least
    one sample on each side, so each expert has data to train on and to stop early with.

    Returns:
        Boolean mask of shape ``(n,)``, True for held-out samples.
    """
    groups = np.zeros(n, dtype=np.int64) if groups is None else groups
    held_out = np.zeros(n, dtype=bool)
    for g in np.unique(groups):
        rows = rng.permutation(np.flatnonzero(groups == g))
        n_val = min(max(1, round(fraction * len(rows))), len(rows) - 1)
        held_out[rows[:n_val]] = True
    return held_out


@contextmanager
def torch_session(seed: int, n_threads: int) -> Iterator[torch.Generator]:
    """Seed torch for weight initialisation and run with ``n_threads`` threads.

    The caller's global torch RNG state and thread count are restored on exit. Yields a local
    generator (seeded with ``seed``) for minibatch shuffling.
    """
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(n_threads)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            yield torch.Generator().manual_seed(seed)
    finally:
        torch.set_num_threads(previous_threads)


def _progressed(key: tuple[float, ...], best: tuple[float, ...], tol: float) -> bool:
    """Whether ``key`` beats ``best`` (lexicographic, lower is better, the last entry a loss)
    by more than the relative ``tol`` in that loss."""
    *head, loss = key
    *best_head, best_loss = best
    return head < best_head or (head == best_head and loss < best_loss * (1 - tol))


def _f32(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(x, dtype=torch.float32)


def _new_regressor(P: np.ndarray, Z: np.ndarray, hidden: tuple[int, ...]):
    """A regressor with scalers fitted on ``P`` and ``Z``, and its standardised training
    tensors ``(module, X, Y)``; call it inside the seeded :func:`torch_session`."""
    in_scaler, out_scaler = Standardizer.fit(P), Standardizer.fit(Z)
    X, Y = _f32(in_scaler.transform(P)), _f32(out_scaler.transform(Z))
    return ScaledMLP((P.shape[1], *hidden, Z.shape[1]), in_scaler, out_scaler), X, Y


def _split(X: torch.Tensor, Y: torch.Tensor, held_out: np.ndarray):
    """``(X_train, Y_train, X_val, Y_val)`` by the held-out mask."""
    mask = torch.as_tensor(held_out)
    return X[~mask], Y[~mask], X[mask], Y[mask]


@dataclass(frozen=True)
class Trainer:
    """Trains the networks of one estimator with one set of optimisation settings.

    Attributes:
        max_epochs: Epoch budget of every stage.
        batch_size: Minibatch size, or ``"auto"`` (see :meth:`batch_for`).
        lr: Adam learning rate (the peak one under ``lr_schedule="cosine"``).
        patience: Stop after this many epochs without held-out progress.
        tol: Relative decrease of the best held-out loss that counts as progress.
        n_threads: Torch threads while training.
        progress: Called with an :class:`EpochReport` after every epoch.
        lr_schedule: ``"constant"``, or ``"cosine"``: the rate decays from ``lr`` to 0 along a
            half cosine over ``max_epochs`` (stepped once per epoch).
    """

    max_epochs: int
    batch_size: int | str
    lr: float
    patience: int
    tol: float
    n_threads: int
    progress: ProgressFn | None
    lr_schedule: str = "constant"

    def batch_for(self, n_train: int) -> int:
        """Minibatch size for ``n_train`` samples.

        ``"auto"`` aims at 32 steps per epoch, clipped to [32, 1024] samples: small sets get
        enough Adam steps per epoch, large sets get batches big enough that an epoch is cheap.
        """
        if self.batch_size == "auto":
            size = min(1024, max(32, math.ceil(n_train / 32)))
        else:
            size = int(self.batch_size)
        return min(size, n_train)

    def regressor(
        self,
        P: np.ndarray,
        Z: np.ndarray,
        held_out: np.ndarray,
        hidden: tuple[int, ...],
        seed: int,
        stage: str,
    ) -> tuple[ScaledMLP, History]:
        """Fit a regressor ``P (n, d) -> Z (n, m)`` with its own scalers (SmoothL1)."""
        with torch_session(seed, self.n_threads) as generator:
            module, X, Y = _new_regressor(P, Z, hidden)
            history = self._fit(module.net, smooth_l1, X, Y, held_out, generator, stage)
        return module, history

    def regressors_jointly(
        self,
        parts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, ...], int, str]],
    ) -> list[tuple[ScaledMLP, History]]:
        """Fit several regressors at once: the same as :meth:`regressor` on each
        ``(P, Z, held_out, hidden, seed, stage)`` of ``parts`` (the same initialisation,
        shuffles, minibatches, Adam and early stopping per expert), but with one batched step
        for all experts still training. Hidden layers narrower than the widest are padded with
        zero units, which get no gradient and stay zero; the results differ from one-by-one
        training by float rounding only. Every part needs the same number of hidden layers."""
        modules, generators, data = [], [], []
        for P, Z, held_out, hidden, seed, _ in parts:
            with torch_session(seed, self.n_threads) as generator:
                module, X, Y = _new_regressor(P, Z, hidden)
            modules.append(module)
            generators.append(generator)
            data.append(_split(X, Y, held_out))
        with torch_session(0, self.n_threads):
            histories = _JointFit(self, [m.net for m in modules], data, generators,
                                  [part[5] for part in parts]).run()
        for module in modules:
            module.eval()
        return list(zip(modules, histories, strict=True))

    def classifier(
        self,
        P: np.ndarray,
        labels: np.ndarray,
        held_out: np.ndarray,
        hidden: tuple[int, ...],
        n_classes: int,
        seed: int,
    ) -> tuple[ScaledMLP, History]:
        """Fit a classifier on ``labels`` (n,): cross-entropy, stopping on held-out accuracy."""
        in_scaler = Standardizer.fit(P)
        X, y = _f32(in_scaler.transform(P)), torch.as_tensor(labels)
        with torch_session(seed, self.n_threads) as generator:
            module = ScaledMLP((P.shape[1], *hidden, n_classes), in_scaler, None)
            history = self._fit(
                module.net, cross_entropy, X, y, held_out, generator, "classifier", accuracy=True
            )
        return module, history

    def mixture(
        self,
        build: Callable[[], Mixture],
        P: np.ndarray,
        Z: np.ndarray,
        held_out: np.ndarray,
        seed: int,
        stage: str,
    ) -> tuple[Mixture, History]:
        """Fit the :class:`Mixture` made by ``build`` through its blended output (SmoothL1 on
        standardised Z). ``build`` runs inside the seeded session so new weights are seeded."""
        with torch_session(seed, self.n_threads) as generator:
            mixture = build()
            Y = _f32(mixture.target_scaler.transform(Z))
            history = self._fit(mixture, smooth_l1, _f32(P), Y, held_out, generator, stage)
        return mixture, history

    def _fit(
        self,
        module: nn.Module,
        loss_fn: LossFn,
        X: torch.Tensor,
        Y: torch.Tensor,
        held_out: np.ndarray,
        generator: torch.Generator,
        stage: str,
        *,
        accuracy: bool = False,
    ) -> History:
        """Train ``module`` on ``X[~held_out] -> Y[~held_out]``; restore the best epoch's weights.

        The best epoch has the lowest held-out loss or, with ``accuracy``, the highest held-out
        accuracy (ties broken by the loss). Training stops after ``patience`` epochs without
        progress: a higher accuracy, or a loss below ``(1 - tol)`` times the best one.
        """
        X_train, Y_train, X_val, Y_val = _split(X, Y, held_out)
        n = len(X_train)
        batch = self.batch_for(n)
        params = [p for p in module.parameters() if p.requires_grad]
        optimizer = torch.optim.Adam(params, lr=self.lr, fused=True)  # ~2x faster steps on CPU
        schedule = (torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, self.max_epochs)
                    if self.lr_schedule == "cosine" else None)
        best_key: tuple[float, ...] | None = None
        best_state: dict[str, torch.Tensor] = {}
        best_epoch = last_progress = 0
        history: History = []
        for epoch in range(1, self.max_epochs + 1):
            module.train()
            order = torch.randperm(n, generator=generator)
            X_epoch, Y_epoch = X_train[order], Y_train[order]  # one gather, then cheap slices
            total = 0.0
            for start in range(0, n, batch):
                xb, yb = X_epoch[start : start + batch], Y_epoch[start : start + batch]
                for p in params:  # cheaper than optimizer.zero_grad on these small nets
                    p.grad = None
                loss = loss_fn(module(xb), yb)
                loss.backward()
                optimizer.step()
                total += loss.item() * len(xb)
            module.eval()
            with torch.inference_mode():
                out = module(X_val)
                val_loss = loss_fn(out, Y_val).item()
                val_acc = (out.argmax(1) == Y_val).double().mean().item() if accuracy else None
            key = (val_loss,) if val_acc is None else (-val_acc, val_loss)
            if best_key is None or _progressed(key, best_key, self.tol):
                last_progress = epoch
            if best_key is None or key < best_key:
                best_key, best_epoch = key, epoch
                best_state = {k: v.detach().clone() for k, v in module.state_dict().items()}
            done = epoch - last_progress >= self.patience or epoch == self.max_epochs
            report = EpochReport(stage, epoch, self.max_epochs, total / n, val_loss, val_acc,
                                 best_epoch, done, optimizer.param_groups[0]["lr"])
            history.append(report.record())
            if self.progress is not None:
                self.progress(report)
            if done:
                break
            if schedule is not None:
                schedule.step()
        module.load_state_dict(best_state)
        module.eval()
        return history


def _padded(rows: Sequence[torch.Tensor], length: int) -> torch.Tensor:
    """Stack ``(n_e, k)`` tensors into ``(E, length, k)``, zero-padded."""
    out = torch.zeros(len(rows), length, rows[0].shape[1])
    for e, r in enumerate(rows):
        out[e, : len(r)] = r
    return out


class _JointFit:
    """The training loop of :meth:`Trainer._fit` (SmoothL1, Adam, early stopping) run for E
    MLPs of equal depth at once on stacked, zero-padded weights ``(E, out, in)``. The stacks
    shrink to the experts still training whenever one stops."""

    def __init__(self, trainer: Trainer, nets: list[nn.Module], data, generators, stages):
        self.trainer, self.nets, self.generators, self.stages = trainer, nets, generators, stages
        layers = [list(net.layers) for net in nets]
        if len({len(ls) for ls in layers}) != 1:
            raise ValueError("joint training needs experts with equal numbers of hidden layers")
        E = len(nets)
        self.params = []  # W_1, b_1, W_2, b_2, ... stacked over the experts
        for depth in range(len(layers[0])):
            out = max(ls[depth].out_features for ls in layers)
            inp = max(ls[depth].in_features for ls in layers)
            W, b = torch.zeros(E, out, inp), torch.zeros(E, out)
            for e, ls in enumerate(layers):
                o, i = ls[depth].weight.shape
                W[e, :o, :i] = ls[depth].weight.detach()
                b[e, :o] = ls[depth].bias.detach()
            self.params += [W.requires_grad_(), b.requires_grad_()]
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        self.step = torch.zeros(E)
        self.n = torch.tensor([len(d[0]) for d in data])
        self.batch = torch.tensor([trainer.batch_for(int(n)) for n in self.n])
        rows = int(self.n.max()) + 1  # one zero row past the longest set: padding points there
        self.X = _padded([d[0] for d in data], rows)
        self.Y = _padded([d[1] for d in data], rows)
        self.n_val = torch.tensor([len(d[2]) for d in data])
        v_max = int(self.n_val.max())
        self.X_val, self.Y_val = _padded([d[2] for d in data], v_max), _padded(
            [d[3] for d in data], v_max)
        self.val_mask = torch.arange(v_max)[None, :] < self.n_val[:, None]
        self.slots = list(range(E))  # the expert in each row of the stacks

    def _keep(self, experts: list[int]) -> None:
        """Shrink every stack to the rows of ``experts``."""
        rows = torch.tensor([self.slots.index(e) for e in experts])
        self.params = [p.detach()[rows].clone().requires_grad_() for p in self.params]
        self.exp_avg = [m[rows] for m in self.exp_avg]
        self.exp_avg_sq = [v[rows] for v in self.exp_avg_sq]
        for name in ("step", "n", "batch", "X", "Y", "n_val", "X_val", "Y_val", "val_mask"):
            setattr(self, name, getattr(self, name)[rows])
        self.slots = list(experts)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        *hidden, last = zip(self.params[::2], self.params[1::2], strict=True)
        for W, b in hidden:
            x = nn.functional.leaky_relu(torch.baddbmm(b[:, None], x, W.transpose(1, 2)),
                                         LEAKY_SLOPE)
        W, b = last
        return torch.baddbmm(b[:, None], x, W.transpose(1, 2))

    def _losses(self, x, y, mask, counts) -> torch.Tensor:
        """Per-row mean SmoothL1 over the samples in ``mask`` ``(E, B)``."""
        err = nn.functional.smooth_l1_loss(self.forward(x), y, reduction="none", beta=1.0)
        per = (err * mask[..., None]).sum(dim=(1, 2))
        return per / (counts.clamp(min=1) * y.shape[2])

    def _epoch_indices(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Each row's shuffled minibatches as ``(steps, E, B)`` sample indices (padding: the
        zero row) and their lengths ``(steps, E)``."""
        E, pad = len(self.slots), self.X.shape[1] - 1
        steps = int(((self.n + self.batch - 1) // self.batch).max())
        idx = torch.full((steps, E, int(self.batch.max())), pad, dtype=torch.long)
        lengths = torch.zeros(steps, E, dtype=torch.long)
        for r, e in enumerate(self.slots):
            n, b = int(self.n[r]), int(self.batch[r])
            k = math.ceil(n / b)
            order = torch.randperm(n, generator=self.generators[e])
            rows = torch.full((k * b,), pad, dtype=torch.long)
            rows[:n] = order
            idx[:k, r, :b] = rows.view(k, b)
            lengths[:k, r] = torch.clamp(n - torch.arange(k) * b, max=b)
        return idx, lengths

    def _adam_step(self, active: torch.Tensor, lr: float) -> None:
        """torch.optim.Adam's update (default betas and eps) on the ``active`` rows only."""
        beta1, beta2, eps = 0.9, 0.999, 1e-8
        self.step += active
        t = self.step.clamp(min=1)
        bc1, bc2_sqrt = 1 - beta1**t, (1 - beta2**t).sqrt()
        with torch.no_grad():
            for p, m, v in zip(self.params, self.exp_avg, self.exp_avg_sq, strict=True):
                shape = (len(self.slots),) + (1,) * (p.dim() - 1)
                a, g = active.view(shape).to(p.dtype), p.grad
                m.add_(a * (1 - beta1) * (g - m))
                v.add_(a * (1 - beta2) * (g * g - v))
                p.sub_(a * (lr / bc1.view(shape)) * m / (v.sqrt() / bc2_sqrt.view(shape) + eps))

    def run(self) -> list[History]:
        t = self.trainer
        E = len(self.nets)
        best_loss = [math.inf] * E
        best_epoch, last_progress = [0] * E, [0] * E
        best_state: list[list[torch.Tensor]] = [[] for _ in range(E)]
        histories: list[History] = [[] for _ in range(E)]
        for epoch in range(1, t.max_epochs + 1):
            lr = t.lr if t.lr_schedule != "cosine" else (
                t.lr * (1 + math.cos(math.pi * (epoch - 1) / t.max_epochs)) / 2)
            idx, lengths = self._epoch_indices()
            masks = torch.arange(idx.shape[2]) < lengths[..., None]  # (steps, E, B)
            rows = torch.arange(len(self.slots))[:, None]
            totals = torch.zeros(len(self.slots))
            for s in range(len(idx)):
                counts = lengths[s]
                for p in self.params:
                    p.grad = None
                losses = self._losses(self.X[rows, idx[s]], self.Y[rows, idx[s]], masks[s],
                                      counts)
                losses.sum().backward()
                totals += losses.detach() * counts
                self._adam_step(counts > 0, lr)
            with torch.no_grad():
                val = self._losses(self.X_val, self.Y_val, self.val_mask, self.n_val).tolist()
            train = (totals / self.n.clamp(min=1)).tolist()
            live = []
            for r, e in enumerate(self.slots):
                if epoch == 1 or val[r] < best_loss[e] * (1 - t.tol):  # as _progressed
                    last_progress[e] = epoch
                if val[r] < best_loss[e]:
                    best_loss[e], best_epoch[e] = val[r], epoch
                    best_state[e] = [p[r].detach().clone() for p in self.params]
                done = epoch - last_progress[e] >= t.patience or epoch == t.max_epochs
                report = EpochReport(self.stages[e], epoch, t.max_epochs, train[r], val[r],
                                     None, best_epoch[e], done, lr)
                histories[e].append(report.record())
                if t.progress is not None:
                    t.progress(report)
                if not done:
                    live.append(e)
            if not live:
                break
            if len(live) < len(self.slots):
                self._keep(live)
        for e, net in enumerate(self.nets):
            for layer, W, b in zip(net.layers, best_state[e][::2], best_state[e][1::2],
                                   strict=True):
                o, i = layer.weight.shape
                with torch.no_grad():
                    layer.weight.copy_(W[:o, :i])
                    layer.bias.copy_(b[:o])
        return histories
