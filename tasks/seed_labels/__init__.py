"""seed_labels stage: deterministic casual/precision segments of a seed episode; see :mod:`.stage` and :mod:`.rules`."""

from tasks.seed_labels.rules import EpisodeEvidence, Segmentation, segment_episode
from tasks.seed_labels.stage import SEGMENTS_FILE, label_episode, load_evidence, segment_seed

__all__ = [
    "SEGMENTS_FILE",
    "EpisodeEvidence",
    "Segmentation",
    "label_episode",
    "load_evidence",
    "segment_episode",
    "segment_seed",
]
