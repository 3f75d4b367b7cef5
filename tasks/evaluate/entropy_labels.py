"""The DemoSpeedup baseline's labels: proxy-policy action entropy -> HDBSCAN -> casual / precision.

    ent = action_entropy(trained_original, data, samples=10, pool=5, bandwidth=1.0)   # per episode (T,)
    codes = label_entropy(ent[0], min_cluster_size=5)                                  # 0 casual, 1 precision
    write_entropy_labels(ent, out_dir, min_cluster_size=5)     # frame_labels.parquet + entropy.parquet

As in DemoSpeedup's public code (see ``shared/REFERENCE.md``): the policy trained on the original data
is the proxy; at every frame ``samples`` action chunks are drawn from ACT's CVAE *prior* (the latent
``z ~ N(0, I)`` replaces the zeros ACT uses at inference); the actions the chunks starting at
``t - pool + 1 .. t`` predict for frame ``t`` are pooled (``pool * samples`` actions), their entropy is
estimated with a Gaussian kernel density (bandwidth 1, in the proxy's normalised action space) and
z-scored per episode; HDBSCAN (``min_cluster_size`` 5) clusters the frames on (z-scored time, z-scored
entropy); clusters whose mean z-entropy is below the episode mean (0) are precision, every other frame
(other clusters and HDBSCAN's noise) casual. The labels are then compiled with the same RBD factors as
ESPADA's. ``pool`` is ours: pooling over every chunk covering a frame (``K`` of them) costs ``K^2``
kernel evaluations per frame; the nearest ``pool`` starts keep the estimate local and cheap.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from tasks.evaluate.policy_train import ACTION, DEVICE, ENV_STATE, STATE, TOP, TrainedPolicy, TrainingData
from tasks.schemas import LABELS, write_table
from tasks.segments import codes_to_segments, segments_table

OBS_IMAGES = "observation.images"  # lerobot's key for the list of camera tensors ACT's model reads

PRECISION = LABELS.index("precision")
CASUAL = LABELS.index("casual")


def kde_entropy(samples: np.ndarray, bandwidth: float = 1.0) -> float:
    """Resubstitution entropy estimate ``-mean_i log p(x_i)`` with an isotropic Gaussian KDE.

    ``samples``: ``(n, d)``. ``p(x) = 1/n sum_j N(x; x_j, h^2 I)``.
    """
    x = np.asarray(samples, dtype=np.float64)
    n, d = x.shape
    sq = np.sum(x * x, axis=1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2 * x @ x.T, 0.0)
    logk = -0.5 * d2 / bandwidth**2 - 0.5 * d * np.log(2 * np.pi * bandwidth**2)
    m = logk.max(axis=1, keepdims=True)
    logp = (m[:, 0] + np.log(np.exp(logk - m).sum(axis=1))) - np.log(n)
    return float(-logp.mean())


def zscore(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    sd = x.std()
    return (x - x.mean()) / sd if sd > 1e-12 else np.zeros_like(x)


def label_entropy(entropy: np.ndarray, min_cluster_size: int = 5) -> np.ndarray:
    """Per-frame codes (0 casual, 1 precision) of one episode from its entropy curve (see module doc)."""
    from sklearn.cluster import HDBSCAN

    entropy = np.asarray(entropy, dtype=np.float64)
    n = entropy.size
    codes = np.full(n, CASUAL, dtype=np.int8)
    if n < min_cluster_size:
        return codes
    ze = zscore(entropy)
    feats = np.stack([zscore(np.arange(n, dtype=np.float64)), ze], axis=1)
    clusters = HDBSCAN(min_cluster_size=min_cluster_size, copy=True).fit_predict(feats)
    for c in np.unique(clusters):
        if c < 0:
            continue
        mine = clusters == c
        if ze[mine].mean() < 0.0:
            codes[mine] = PRECISION
    return codes


@torch.no_grad()
def sample_prior_chunks(
    trained: TrainedPolicy,
    state: np.ndarray,
    env_state: np.ndarray,
    samples: int,
    batch_frames: int = 64,
    images: np.ndarray | None = None,
) -> np.ndarray:
    """``(T, samples, K, A)`` normalised action chunks with latents from ACT's prior ``N(0, I)``.

    ACT feeds its latent through ``encoder_latent_input_proj``; a forward pre-hook replaces the zeros ACT
    uses at inference with standard-normal draws, which is sampling from the prior. ``images``
    (``(T, H, W, 3)`` uint8) are the top-camera frames of an image-based proxy (``gpu`` profile).
    """
    policy = trained.policy
    if trained.spec.kind != "act" or not policy.config.use_vae:
        raise ValueError("the entropy baseline needs an ACT proxy trained with its CVAE (use_vae)")
    if trained.spec.image and images is None:
        raise ValueError("the proxy ACT is image-based: pass the episode's top-camera frames")
    norm = trained.norm
    s = torch.from_numpy(norm(STATE, state.astype(np.float32)))
    e = torch.from_numpy(norm(ENV_STATE, env_state.astype(np.float32)))
    proj = policy.model.encoder_latent_input_proj
    handle = proj.register_forward_pre_hook(lambda _m, args: (torch.randn_like(args[0]),))
    try:
        policy.eval()
        out = []
        for a in range(0, len(s), batch_frames):
            bs, be = s[a : a + batch_frames], e[a : a + batch_frames]
            batch = {
                STATE: bs.repeat_interleave(samples, 0).to(DEVICE),
                ENV_STATE: be.repeat_interleave(samples, 0).to(DEVICE),
            }
            if trained.spec.image and images is not None:
                im = torch.from_numpy(norm(TOP, images[a : a + batch_frames]))
                batch[OBS_IMAGES] = [im.repeat_interleave(samples, 0).to(DEVICE)]  # type: ignore[assignment]
            chunk = policy.model(batch)[0]
            out.append(chunk.reshape(len(bs), samples, *chunk.shape[1:]).cpu().numpy())
    finally:
        handle.remove()
    return np.concatenate(out)


def pooled_entropy(chunks: np.ndarray, pool: int, bandwidth: float) -> np.ndarray:
    """Per frame ``t``: KDE entropy of the actions for ``t`` predicted by chunks starting at ``t-pool+1..t``."""
    T, _, K, _ = chunks.shape
    out = np.empty(T)
    for t in range(T):
        starts = range(max(0, t - min(pool, K) + 1), t + 1)
        acts = np.concatenate([chunks[s, :, t - s, :] for s in starts])
        out[t] = kde_entropy(acts, bandwidth)
    return out


def action_entropy(
    trained: TrainedPolicy, data: TrainingData, samples: int, pool: int, bandwidth: float
) -> list[np.ndarray]:
    """Per episode of ``data``, the per-frame action entropy under the proxy policy (not z-scored)."""
    images = data.images if trained.spec.image else [None] * len(data.state)
    return [
        pooled_entropy(sample_prior_chunks(trained, s, e, samples, images=im), pool, bandwidth)
        for s, e, im in zip(data.state, data.env_state, images, strict=True)
    ]


def write_entropy_labels(
    entropy: list[np.ndarray], out_dir: Path, min_cluster_size: int, episode_indices: list[int] | None = None
) -> dict[str, Any]:
    """``frame_labels.parquet`` (the compile stage's input), ``segments.parquet`` (the same labels as runs,
    source ``entropy``, for ``espada evaluate segments``) and ``entropy.parquet`` in ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    eps = episode_indices if episode_indices is not None else list(range(len(entropy)))
    cols: dict[str, list[Any]] = {"episode_index": [], "frame_index": [], "label": [], "forced": []}
    ent_cols: dict[str, list[Any]] = {"episode_index": [], "frame_index": [], "entropy": [], "z_entropy": []}
    precision = 0
    seg_tables = []
    for ep, h in zip(eps, entropy, strict=True):
        codes = label_entropy(h, min_cluster_size)
        seg_tables.append(segments_table(ep, codes_to_segments(codes), source="entropy"))
        precision += int((codes == PRECISION).sum())
        n = h.size
        cols["episode_index"] += [ep] * n
        cols["frame_index"] += list(range(n))
        cols["label"] += [LABELS[c] for c in codes]
        cols["forced"] += [False] * n
        ent_cols["episode_index"] += [ep] * n
        ent_cols["frame_index"] += list(range(n))
        ent_cols["entropy"] += h.tolist()
        ent_cols["z_entropy"] += zscore(h).tolist()
    write_table(cols, out_dir / "frame_labels.parquet", "frame_labels")
    write_table(pa.concat_tables(seg_tables), out_dir / "segments.parquet", "segments")
    pq.write_table(pa.table(ent_cols), out_dir / "entropy.parquet")
    total = sum(h.size for h in entropy)
    return {"episodes": len(entropy), "frames": total, "precision_fraction": precision / max(total, 1)}


__all__ = [
    "ACTION",
    "action_entropy",
    "kde_entropy",
    "label_entropy",
    "pooled_entropy",
    "sample_prior_chunks",
    "write_entropy_labels",
]
