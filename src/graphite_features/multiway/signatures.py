"""Which pairs to register: a global signature per scan from its patch descriptors, and the candidate pairs.

Registering every pair of N scans costs N (N - 1) / 2 registrations; most pairs of a large job do
not overlap at all. Each scan gets a signature pooled from its patch descriptors (VLAD: the
descriptors' residuals to a small codebook of visual words, summed per word, normalised), and two
scans that see the same surfaces share descriptors and so have similar signatures. Each scan is
paired with its ``top_k`` most similar scans and, when the scans come as a sequence, with its next
few neighbours in input order: about N (top_k + neighbours) pairs, each with the reasons it was tried.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..errors import InvalidArgumentError


@dataclass
class Candidate:
    """A pair to register: scans ``i`` < ``j`` (input positions) and why it was chosen.

    ``reasons`` holds ``"sequence"`` (neighbours in input order), ``"similar"`` (one is among the
    other's ``top_k`` most similar scans) and ``"joining"`` (tried to join two components).
    ``similarity`` is the cosine of their signatures.
    """

    i: int
    j: int
    similarity: float
    reasons: list[str] = field(default_factory=list)


def sample_rows(descriptors: np.ndarray, count: int, seed: int) -> np.ndarray:
    """At most ``count`` rows of (S, D) ``descriptors``, drawn without replacement with ``default_rng(seed)``."""
    if len(descriptors) <= count:
        return descriptors
    return descriptors[np.sort(np.random.default_rng(seed).choice(len(descriptors), count, replace=False))]


def fit_codebook(samples: np.ndarray, words: int, seed: int = 0) -> np.ndarray:
    """(W, D) visual words: k-means (k-means++ start, seeded) of (M, D) sampled descriptors; W <= min(words, M)."""
    from scipy.cluster.vq import kmeans2

    samples = np.asarray(samples, dtype=np.float64)
    if samples.ndim != 2 or len(samples) == 0:
        raise InvalidArgumentError(f"codebook samples must be a non-empty (M, D) array, got shape {samples.shape}")
    k = min(int(words), len(np.unique(samples, axis=0)))
    centres, _ = kmeans2(samples, k, minit="++", seed=np.random.default_rng(seed))
    return centres


def vlad(descriptors: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """(W * D,) float32 unit VLAD signature of (S, D) descriptors against a (W, D) codebook.

    Residuals to the nearest word are summed per word, each word's sum normalised (intra-normalisation),
    then signed square roots and a final L2 normalisation (the usual power-normalised VLAD).
    """
    desc = np.asarray(descriptors, dtype=np.float64)
    d2 = (desc ** 2).sum(1)[:, None] - 2 * desc @ codebook.T + (codebook ** 2).sum(1)[None]
    nearest = np.argmin(d2, axis=1)
    sums = np.zeros_like(codebook)
    np.add.at(sums, nearest, desc - codebook[nearest])
    norms = np.linalg.norm(sums, axis=1, keepdims=True)
    sums = np.divide(sums, norms, out=np.zeros_like(sums), where=norms > 0)
    v = np.sign(sums) * np.sqrt(np.abs(sums))
    v = v.reshape(-1)
    n = np.linalg.norm(v)
    return (v / n if n > 0 else v).astype(np.float32)


def signatures(descriptor_sets: Iterable[np.ndarray], codebook: np.ndarray) -> np.ndarray:
    """(N, W * D) signatures of N scans' descriptors (one (S, D) array at a time: only one scan is held)."""
    return np.stack([vlad(d, codebook) for d in descriptor_sets])


def candidate_pairs(similarity: np.ndarray, top_k: int, sequence_neighbours: int, order: Sequence[int] | None = None) -> list[Candidate]:
    """The pairs to register among N scans, each with its reasons.

    Args:
        similarity: (N, N) symmetric signature similarities (cosines).
        top_k: each scan's most similar scans paired with it.
        sequence_neighbours: each scan paired with the next this many scans of ``order``; 0: none.
        order: the scans in input order (default 0 .. N-1); only these are paired.

    Returns:
        Candidates with i < j, sorted by (i, j).
    """
    n = len(similarity)
    order = list(range(n)) if order is None else list(order)
    chosen: dict[tuple[int, int], Candidate] = {}

    def add(a: int, b: int, reason: str) -> None:
        i, j = min(a, b), max(a, b)
        cand = chosen.setdefault((i, j), Candidate(i, j, float(similarity[i, j])))
        if reason not in cand.reasons:
            cand.reasons.append(reason)

    for k, a in enumerate(order):
        for b in order[k + 1:k + 1 + sequence_neighbours]:
            add(a, b, "sequence")
    members = np.array(order)
    for a in order:
        others = members[members != a]
        ranked = others[np.argsort(-similarity[a, others], kind="stable")[:top_k]]
        for b in ranked:
            add(a, int(b), "similar")
    return [chosen[k] for k in sorted(chosen)]


def joining_pairs(similarity: np.ndarray, labels: dict[int, int], tried: set[tuple[int, int]], per_component: int) -> list[Candidate]:
    """Untried pairs that could join components: for each component, its ``per_component`` most similar
    pairs with scans outside it.

    Args:
        similarity: (N, N) signature similarities. labels: scan -> component. tried: (i, j), i < j, pairs already registered.
    """
    scans = np.array(sorted(labels))
    comp = np.array([labels[s] for s in scans])
    chosen: dict[tuple[int, int], Candidate] = {}
    for c in np.unique(comp):
        inside, outside = scans[comp == c], scans[comp != c]
        if not len(outside):
            continue
        sub = similarity[np.ix_(inside, outside)]
        taken = 0
        for flat in np.argsort(-sub, axis=None, kind="stable"):
            a, b = int(inside[flat // len(outside)]), int(outside[flat % len(outside)])
            key = (min(a, b), max(a, b))
            if key in tried:
                continue
            if key not in chosen:
                chosen[key] = Candidate(key[0], key[1], float(similarity[a, b]), ["joining"])
            taken += 1
            if taken == per_component:
                break
    return [chosen[k] for k in sorted(chosen)]
