"""Training and evaluation of the cross-view encoders (the paper's stage-1 recipe).

Recipe: two ConvNeXt encoders, symmetric InfoNCE over the batch (learnable temperature), AdamW (lr 1e-4),
ReduceLROnPlateau on the validation loss, street views cropped from panoramas at a random yaw with a field of view
drawn from {70, 90, 120} degrees, optional hard negatives by GPS distance (each batch made of groups of
geographically nearest locations). Validation recall@1/5/10/1% every epoch.

Reproducible and resumable: the order of epoch ``e`` and every sample's yaw and FOV derive from ``(seed, e, i)``
only, and the run's whole state (weights, optimiser, scheduler, counters, history) is saved to
``OUT/train_state.pt`` at every epoch end, every ``checkpoint_every`` steps and on Ctrl-C; ``resume=True`` continues
from the saved step and ends with the weights an uninterrupted run gives.

Files in ``OUT``: ``model.safetensors`` (latest weights + spec), ``best.safetensors`` (best validation recall@5),
``train_state.pt`` (torch file read with ``weights_only=True``), ``history.json``, ``curves.png``.
"""
from __future__ import annotations

import io
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from peng_geo.crossview.checkpoint import load_backbone, save_model
from peng_geo.crossview.data import FOVS, PairSet, Sample, batch_tensors
from peng_geo.crossview.model import CrossViewModel, ModelSpec, choose_device, infonce_loss
from peng_geo.errors import CrossViewError
from peng_geo.fileio import atomic_write_bytes, atomic_write_json

STATE_FILE = "train_state.pt"
_VAL_EPOCH = 10**6           # rng stream of the (fixed) validation views
# Settings that may differ between an interrupted run and its resumption.
_RESUMABLE = {"epochs", "device", "checkpoint_every"}


@dataclass(frozen=True)
class TrainConfig:
    arch: str = "convnext_tiny"
    embed_dim: int = 768
    image_size: int = 128             # satellite S x S, street S x 3S/4 (4:3 like the 640 x 480 queries)
    heading_aligned: bool = True
    epochs: int = 50
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 0.01
    plateau_factor: float = 0.5
    plateau_patience: int = 2
    fovs: tuple[float, ...] = FOVS
    val_fov: float = 90.0
    hard_negatives: bool = False
    hard_negative_group: int = 4
    seed: int = 0
    device: str = "auto"
    checkpoint_every: int = 0         # steps; 0: at epoch ends only
    init: str | None = None           # a timm/Sample4Geo backbone (safetensors/torch) loaded into both encoders

    def __post_init__(self) -> None:
        checks = [("epochs", self.epochs >= 1), ("batch_size", self.batch_size >= 2), ("lr", self.lr > 0),
                  ("image_size", self.image_size >= 32), ("hard_negative_group", self.hard_negative_group >= 2),
                  ("fovs", len(self.fovs) >= 1 and all(0 < f < 180 for f in self.fovs)),
                  ("val_fov", 0 < self.val_fov < 180), ("checkpoint_every", self.checkpoint_every >= 0)]
        for name, ok in checks:
            if not ok:
                raise CrossViewError(f"TrainConfig.{name} is out of range: {getattr(self, name)!r}")
        object.__setattr__(self, "fovs", tuple(float(f) for f in self.fovs))

    @property
    def spec(self) -> ModelSpec:
        s = self.image_size
        return ModelSpec(arch=self.arch, embed_dim=self.embed_dim, street_size=(s, int(round(s * 0.75))),
                         satellite_size=(s, s), heading_aligned=self.heading_aligned)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["fovs"] = list(self.fovs)
        return d


# ---------------------------------------------------------------------------------------------- batches
def epoch_order(n: int, batch_size: int, seed: int, epoch: int, positions: np.ndarray | None = None,
                group: int = 0) -> list[list[int]]:
    """The batches of one epoch (lists of location indices; a last batch of fewer than 2 is dropped).

    With ``positions`` and ``group``: hard negatives by GPS distance -- each batch is built from groups of a random
    anchor and its ``group - 1`` nearest locations not yet used this epoch."""
    rng = np.random.default_rng([seed, epoch])
    perm = rng.permutation(n)
    if positions is not None and group >= 2:
        from scipy.spatial import cKDTree
        tree, used, order = cKDTree(positions), np.zeros(n, bool), []
        k_query = min(n, 4 * group)
        for a in perm:
            if used[a]:
                continue
            _, near = tree.query(positions[a], k=k_query)
            members = [int(j) for j in np.atleast_1d(near) if not used[j]][:group]
            if a not in members:
                members = [int(a)] + members[:group - 1]
            used[members] = True
            order.extend(members)
        perm = np.array(order)
    batches = [perm[i:i + batch_size].tolist() for i in range(0, n, batch_size)]
    return [b for b in batches if len(b) >= 2]


def samples_for(pairs: PairSet, indices: Sequence[int], seed: int, epoch: int, fovs: Sequence[float]) -> list[Sample]:
    return [pairs.sample(i, np.random.default_rng([seed, epoch, int(i)]), fovs) for i in indices]


# ---------------------------------------------------------------------------------------------- evaluation
@torch.no_grad()
def embed_pairs(model: CrossViewModel, pairs: PairSet, *, fov: float = 90.0, seed: int = 0, batch_size: int = 64,
                device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """(street (N, D), satellite (N, D)) embeddings of every location, street views at a fixed random yaw (from
    ``seed``) and field of view ``fov``."""
    model.eval()
    device = torch.device(device)
    streets, sats = [], []
    for start in range(0, len(pairs), batch_size):
        idx = list(range(start, min(start + batch_size, len(pairs))))
        x, y = batch_tensors(pairs, idx, samples_for(pairs, idx, seed, _VAL_EPOCH, (fov,)), model.spec)
        streets.append(model.embed_street(x.to(device)).float().cpu())
        sats.append(model.embed_satellite(y.to(device)).float().cpu())
    return torch.cat(streets), torch.cat(sats)


def recall_at(sims: np.ndarray, ks: Sequence[int]) -> dict[int, float]:
    """Fraction of rows whose diagonal entry ranks within the top k of its row (ties count against)."""
    sims = np.asarray(sims, float)
    pos = np.diag(sims)[:, None]
    rank = (sims > pos).sum(1) + ((sims == pos).sum(1) - 1)   # 0 = first
    return {int(k): float(np.mean(rank < k)) for k in ks}


def recall_metrics(sims: np.ndarray) -> dict[str, float]:
    """recall@1, @5, @10 and @1% (top max(1, round(N/100))) of a street x satellite similarity matrix, and the
    chance levels (k / N) of each."""
    n = sims.shape[0]
    k1 = max(1, int(round(n / 100)))
    r = recall_at(sims, (1, 5, 10, k1))
    return {"n": n, "r@1": r[1], "r@5": r[5], "r@10": r[10], "r@1%": r[k1], "k@1%": k1,
            "chance@1": 1 / n, "chance@5": min(1.0, 5 / n), "chance@10": min(1.0, 10 / n), "chance@1%": k1 / n}


def evaluate_pairs(model: CrossViewModel, pairs: PairSet, *, fov: float = 90.0, seed: int = 0,
                   batch_size: int = 64, device: torch.device | str = "cpu") -> dict[str, float]:
    """Stage 1 alone on a pair set: recall@k of each street view among all tiles, chance levels, InfoNCE loss."""
    s, g = embed_pairs(model, pairs, fov=fov, seed=seed, batch_size=batch_size, device=device)
    sims = (s @ g.T)
    out = recall_metrics(sims.numpy())
    with torch.no_grad():
        out["loss"] = float(infonce_loss(model.logit_scale.detach().cpu().exp().clamp(max=100.0) * sims))
    return out


# ---------------------------------------------------------------------------------------------- training
@dataclass
class _State:
    epoch: int = 0                 # the epoch in progress (or next)
    step_in_epoch: int = 0         # batches of it already done
    global_step: int = 0
    loss_sum: float = 0.0          # over the epoch's steps so far
    history: list = field(default_factory=list)
    best_r5: float = -1.0
    train_seconds: float = 0.0


def _save_state(out: Path, model: CrossViewModel, opt, sched, st: _State, cfg: TrainConfig) -> None:
    buf = io.BytesIO()
    torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "counters": {k: v for k, v in asdict(st).items() if k != "history"},
                "history_json": json.dumps(st.history), "config_json": json.dumps(cfg.to_dict())}, buf)
    atomic_write_bytes(out / STATE_FILE, buf.getvalue())


def _load_state(out: Path) -> dict:
    path = out / STATE_FILE
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CrossViewError(f"{path} could not be read as a training state ({type(exc).__name__}: {exc}); delete "
                             "it to start over, or choose another output folder") from None


def train(cfg: TrainConfig, train_set: PairSet, val_set: PairSet | None, out: str | Path, *, resume: bool = False,
          progress: bool = True, max_steps: int | None = None,
          log: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Train (or resume training) and return ``{"history": [...], "final": {...}, "out": ...}``.

    ``max_steps``: stop after this many optimiser steps in this call, saving the state (a later ``resume=True`` call
    continues exactly there). ``log``: one line per epoch (None: silent)."""
    out = Path(out)
    log = log or (lambda _msg: None)
    if len(train_set) < 2:
        raise CrossViewError(f"{train_set.name}: training needs at least 2 locations, got {len(train_set)}")
    state_path = out / STATE_FILE
    saved = None
    if state_path.is_file():
        if not resume:
            raise CrossViewError(f"{out} already holds a training run ({STATE_FILE}); resume it or choose another "
                                 "output folder", hint="pass resume=True", cli_hint="pass --resume")
        saved = _load_state(out)
        old = json.loads(saved["config_json"])
        diff = sorted(k for k in set(old) | set(cfg.to_dict())
                      if k not in _RESUMABLE and old.get(k) != cfg.to_dict().get(k))
        if diff:
            was = ", ".join(f"{k}={old.get(k)!r}" for k in diff)
            raise CrossViewError(f"{state_path} was trained with other settings ({was}); resume with the same "
                                 "settings or choose another output folder")
    device = choose_device(cfg.device)
    torch.manual_seed(cfg.seed)
    model = CrossViewModel(cfg.spec)
    if cfg.init and saved is None:
        for r in load_backbone(model, cfg.init):
            log(f"init from {cfg.init}: {r.summary()}")
    model.to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=cfg.plateau_factor,
                                                       patience=cfg.plateau_patience)
    st = _State()
    if saved is not None:
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        st = _State(**saved["counters"], history=json.loads(saved["history_json"]))
        log(f"resuming {out} at epoch {st.epoch + 1}, step {st.step_in_epoch} ({st.global_step} steps done)")
    out.mkdir(parents=True, exist_ok=True)
    group = cfg.hard_negative_group if cfg.hard_negatives else 0
    if cfg.hard_negatives and train_set.positions is None:
        raise CrossViewError(f"{train_set.name} has no positions, so hard negatives by GPS distance are not "
                             "possible", hint="set hard_negatives=False", cli_hint="leave out --hard-negatives")
    steps_this_call = 0
    from tqdm import tqdm
    try:
        while st.epoch < cfg.epochs:
            batches = epoch_order(len(train_set), cfg.batch_size, cfg.seed, st.epoch, train_set.positions, group)
            bar = tqdm(total=len(batches), initial=st.step_in_epoch, desc=f"epoch {st.epoch + 1}/{cfg.epochs}",
                       disable=not progress, leave=False, unit="batch")
            t0 = time.perf_counter()
            while st.step_in_epoch < len(batches):
                if max_steps is not None and steps_this_call >= max_steps:
                    st.train_seconds += time.perf_counter() - t0
                    _save_state(out, model, opt, sched, st, cfg)
                    bar.close()
                    return {"history": st.history, "final": None, "out": str(out), "stopped_at": st.global_step}
                idx = batches[st.step_in_epoch]
                model.train()
                x, y = batch_tensors(train_set, idx, samples_for(train_set, idx, cfg.seed, st.epoch, cfg.fovs),
                                     cfg.spec)
                loss = infonce_loss(model.logits(model.embed_street(x.to(device)), model.embed_satellite(y.to(device))))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                st.loss_sum += float(loss.detach())
                st.step_in_epoch += 1
                st.global_step += 1
                steps_this_call += 1
                bar.update(1)
                bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
                if cfg.checkpoint_every and st.global_step % cfg.checkpoint_every == 0:
                    st.train_seconds += time.perf_counter() - t0
                    t0 = time.perf_counter()
                    _save_state(out, model, opt, sched, st, cfg)
            bar.close()
            st.train_seconds += time.perf_counter() - t0
            row = {"epoch": st.epoch + 1, "step": st.global_step, "train_loss": st.loss_sum / max(len(batches), 1),
                   "lr": opt.param_groups[0]["lr"], "train_seconds": st.train_seconds}
            if val_set is not None and len(val_set) >= 2:
                m = evaluate_pairs(model, val_set, fov=cfg.val_fov, seed=cfg.seed, device=device)
                row.update({f"val_{k}": v for k, v in m.items()})
                sched.step(m["loss"])
            else:
                sched.step(row["train_loss"])
            st.history.append(row)
            st.epoch, st.step_in_epoch, st.loss_sum = st.epoch + 1, 0, 0.0
            info = {"epoch": row["epoch"], "train": train_set.name, "val_set": getattr(val_set, "name", None),
                    "config": cfg.to_dict(), "val": {k: v for k, v in row.items() if k.startswith("val_")}}
            save_model(model, out / "model.safetensors", info)
            if row.get("val_r@5", -1.0) > st.best_r5 or val_set is None:
                st.best_r5 = row.get("val_r@5", -1.0)
                save_model(model, out / "best.safetensors", info)
            _save_state(out, model, opt, sched, st, cfg)
            atomic_write_json(out / "history.json", st.history, indent=1)
            plot_curves(st.history, out / "curves.png")
            log(_epoch_line(row))
    except KeyboardInterrupt:
        _save_state(out, model, opt, sched, st, cfg)
        log(f"interrupted: state saved at epoch {st.epoch + 1}, step {st.step_in_epoch}; rerun with resume to "
            "continue")
        raise
    return {"history": st.history, "final": st.history[-1] if st.history else None, "out": str(out),
            "stopped_at": st.global_step}


def _epoch_line(row: dict) -> str:
    text = f"epoch {row['epoch']}: train loss {row['train_loss']:.4f}, lr {row['lr']:.2e}"
    if "val_r@1" in row:
        text += (f"; val loss {row['val_loss']:.4f}, recall@1 {row['val_r@1']:.3f} @5 {row['val_r@5']:.3f} "
                 f"@10 {row['val_r@10']:.3f} @1% {row['val_r@1%']:.3f} (chance@5 {row['val_chance@5']:.3f}, "
                 f"N={row['val_n']})")
    return text + f"; {row['train_seconds']:.0f} s"


def plot_curves(history: list[dict], path: str | Path) -> Path:
    """Loss (train, validation) and validation recall@1/5/10/1% per epoch, with recall@5's chance level."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ep = [h["epoch"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    a.plot(ep, [h["train_loss"] for h in history], "o-", label="train")
    if history and "val_loss" in history[0]:
        a.plot(ep, [h["val_loss"] for h in history], "s-", label="validation")
        for key, style in (("r@1", "o-"), ("r@5", "s-"), ("r@10", "^-"), ("r@1%", "d-")):
            b.plot(ep, [h[f"val_{key}"] for h in history], style, label=f"recall{key[1:]}")
        b.axhline(history[-1]["val_chance@5"], color="0.5", ls="--", label="chance @5")
        b.set_ylim(0, 1.02)
    a.set_xlabel("epoch"), a.set_ylabel("symmetric InfoNCE"), a.legend(), a.grid(alpha=0.3)
    b.set_xlabel("epoch"), b.set_ylabel("validation recall"), b.grid(alpha=0.3)
    if b.lines:
        b.legend(fontsize=8)
    fig.suptitle("cross-view encoders: loss and recall per epoch")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def chance_recall_any(num_nodes: int, num_true: int, k: int) -> float:
    """Chance that k nodes drawn at random from ``num_nodes`` include at least one of ``num_true``."""
    if k >= num_nodes:
        return 1.0
    miss = math.comb(num_nodes - num_true, k) / math.comb(num_nodes, k) if num_nodes - num_true >= k else 0.0
    return 1.0 - miss


def evaluate_queries(city: str | Path, weights: str | Path, *, nodes: str = "primary", ks: Sequence[int] = (1, 5, 10),
                     use_heading: bool = True, index_dir: str | Path | None = None, device: str = "auto",
                     batch_size: int = 32) -> dict[str, Any]:
    """Stage 1 alone on a synthetic city's queries through the ``crossview`` back end: recall@k that the top k
    junctions include an end of the query's true edge, with the chance level of each (k junctions drawn at random)."""
    from peng_geo.localisation import Query
    from peng_geo.references.store import ReferenceStore, StoreConfig
    from peng_geo.retrieval import get_backend
    from peng_geo.synth import load_synth_city
    c = load_synth_city(city)
    root = Path(index_dir) if index_dir is not None else Path(city) / "refstore"
    store = ReferenceStore(root, Path(city), c.graph, StoreConfig(), {})
    backend = get_backend("crossview", weights=str(weights), nodes=nodes, device=device, batch_size=batch_size)
    t0 = time.perf_counter()
    backend.prepare(store)
    t_index = time.perf_counter() - t0
    queries = [Query(image=q.image, heading_deg=q.yaw_deg if use_heading else None, id=q.id) for q in c.queries]
    t0 = time.perf_counter()
    scored = backend.score_batch(queries)
    t_query = (time.perf_counter() - t0) / max(len(queries), 1)
    hits = {int(k): 0 for k in ks}
    for q, s in zip(c.queries, scored):
        e = c.graph.edges[q.edge]
        valid = np.flatnonzero(~s.invalid)
        ranked = s.nodes[valid[np.argsort(-s.scores[valid], kind="stable")]]
        for k in hits:
            hits[k] += bool({e.u, e.v} & set(ranked[:k].tolist()))
    P = len(c.graph.primary_indices())
    n = max(len(c.queries), 1)
    return {"city": str(city), "queries": len(c.queries), "junctions": P, "nodes": nodes, "heading": use_heading,
            **{f"recall@{k}": hits[k] / n for k in hits},
            **{f"chance@{k}": chance_recall_any(P, 2, k) for k in hits},
            "index_seconds": t_index, "index_reused": backend.index_reused, "seconds_per_query": t_query}
