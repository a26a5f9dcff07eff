"""Experience-association graph and indirect correspondences (paper §III-A.2).

Vertices are experiences (dataset indices); an edge joins a query experience to each of the k previous
experiences it was matched with, carrying the direct frame map (query frame → reference frame) and the
cost "replaced frames ÷ all query frames". Correspondences between any two experiences follow the
minimum-cost path, composing the frame maps hop by hop; a hop walked against its direction uses the
inverted map.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import networkx as nx
import numpy as np

from selfsup_jax.place_recognition.validation import DirectCorrespondences


def invert_map(forward: np.ndarray, num_reference: int) -> np.ndarray:
    """Inverts a frame map: for each reference frame, the query frame whose forward image hits it.

    When several query frames map onto the reference frame the middle one of them is taken; when none
    does, the query frames whose image is nearest to it are the candidates (again the middle one).

    Args:
      forward: (Nq,) int, forward[q] = reference frame of query frame q.
      num_reference: Nr, number of reference frames.
    Returns:
      (Nr,) int64 query frame for every reference frame.
    """
    forward = np.asarray(forward, np.int64)
    if forward.ndim != 1 or forward.size == 0:
        raise ValueError(f"forward map must be a non-empty (Nq,) array, got shape {forward.shape}")
    gap = np.abs(forward[None, :] - np.arange(num_reference)[:, None])  # (Nr, Nq)
    nearest = gap == gap.min(axis=1, keepdims=True)
    # Index of the middle True in each row: the (count // 2)-th hit in query order.
    rank = np.cumsum(nearest, axis=1) - 1
    middle = nearest & (rank == (nearest.sum(axis=1, keepdims=True) // 2))
    return np.argmax(middle, axis=1).astype(np.int64)


@dataclasses.dataclass(frozen=True)
class Correspondence:
    """Frame map from a source experience to a target experience through the graph.

    Attributes:
      frames: (Ns,) int64 target frame of each source frame.
      path: experience indices from source to target (inclusive).
      cost: sum of the edge costs along the path.
    """

    frames: np.ndarray
    path: tuple[int, ...]
    cost: float

    @property
    def hops(self) -> int:
        return len(self.path) - 1


class ExperienceGraph:
    """Locally connected graph over experiences with direct correspondences on its edges.

    Args:
      lengths: number of frames of each experience, in dataset order.
      direct: {(query, reference): DirectCorrespondences}, experience indices; each map has one entry
        per query frame with values in the reference's frame range.
      names: optional experience names (for messages and plots).
    """

    def __init__(self, lengths: Sequence[int], direct: Mapping[tuple[int, int], DirectCorrespondences],
                 names: Sequence[str] | None = None):
        self.lengths = [int(n) for n in lengths]
        self.names = list(names) if names is not None else [str(i) for i in range(len(self.lengths))]
        self.graph = nx.Graph()
        for i, name in enumerate(self.names):
            self.graph.add_node(i, name=name, length=self.lengths[i])
        for (q, r), corr in direct.items():
            if q == r or not (0 <= q < len(self.lengths) and 0 <= r < len(self.lengths)):
                raise ValueError(f"direct correspondences ({q}, {r}) do not join two distinct experiences")
            if len(corr) != self.lengths[q]:
                raise ValueError(f"direct map {self.names[q]} → {self.names[r]} has {len(corr)} entries, "
                                 f"expected {self.lengths[q]} (one per query frame)")
            if corr.reference.min() < 0 or corr.reference.max() >= self.lengths[r]:
                raise ValueError(f"direct map {self.names[q]} → {self.names[r]} points outside the "
                                 f"reference's {self.lengths[r]} frames")
            if self.graph.has_edge(q, r):
                raise ValueError(f"experiences {self.names[q]} and {self.names[r]} are matched twice")
            self.graph.add_edge(q, r, cost=corr.cost, query=q, reference=r, frames=corr.reference)
        self._inverse: dict[tuple[int, int], np.ndarray] = {}

    def edge_map(self, a: int, b: int) -> np.ndarray:
        """(N_a,) int64 frame map from experience a to its neighbour b (direct or inverted)."""
        if not self.graph.has_edge(a, b):
            raise KeyError(f"experiences {self.names[a]} and {self.names[b]} are not directly matched")
        edge = self.graph.edges[a, b]
        if edge["query"] == a:
            return edge["frames"]
        if (a, b) not in self._inverse:
            self._inverse[(a, b)] = invert_map(edge["frames"], self.lengths[a])
        return self._inverse[(a, b)]

    def path(self, source: int, target: int) -> list[int]:
        """Minimum-cost path of experiences from source to target (Dijkstra on the edge costs)."""
        try:
            return nx.shortest_path(self.graph, source, target, weight="cost")
        except nx.NetworkXNoPath:
            raise ValueError(f"experiences {self.names[source]} and {self.names[target]} are not "
                             f"connected in the experience graph") from None

    def correspondence(self, source: int, target: int) -> Correspondence:
        """Frame map from source to target along the minimum-cost path."""
        path = self.path(source, target)
        frames = np.arange(self.lengths[source], dtype=np.int64)
        cost = 0.0
        for a, b in zip(path[:-1], path[1:]):
            frames = self.edge_map(a, b)[frames]
            cost += self.graph.edges[a, b]["cost"]
        return Correspondence(frames, tuple(path), cost)

    def edge_costs(self) -> dict[tuple[int, int], float]:
        """{(query, reference): cost} of every edge."""
        return {(d["query"], d["reference"]): d["cost"] for _, _, d in self.graph.edges(data=True)}
