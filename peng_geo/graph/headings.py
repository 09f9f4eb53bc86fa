"""Checking reference headings: a compass is compared with what the images and the GNSS track say.

A phone's compass is often wrong by tens of degrees and, for whole stretches, by 180 deg (a magnetometer not yet
calibrated, a phone held in landscape the other way round); the graph builder used to take it as it came. The
evidence it is checked against, per image:

* **images** (preferred): the relative pose of the image with its neighbour along the capture sequence (SIFT,
  essential matrix) gives the direction of the neighbour *in the camera's own frame*; with the GNSS bearing between
  the two positions that is the camera's heading, whichever way it faces (forward, sideways, backwards). GNSS
  metres off moves that bearing by a few degrees at 5-10 m spacing, far inside the 90 deg that flags a heading.
* **travel** (fallback, where the images give no pose): the direction of travel. Only a forward-facing capture
  agrees with it, so a disagreement there is reported as weaker evidence (``"against": "travel"``).

A heading that disagrees with its evidence by more than :data:`DISAGREE_DEG` is flagged; consecutive flagged images
of a sequence make one stretch, reported with its images named. ``heading_source`` then chooses each image's yaw:

* ``"compass"``: the compass where given (flags are reported but not acted on), else the direction of travel;
* ``"travel"``: the direction of travel everywhere it is known (the camera is taken to face forward);
* ``"auto"``: the compass where given, unless the images contradict it; a contradicted heading that the images put
  within :data:`FLIP_MATCH_DEG` of its reverse is a flip and becomes the reversed compass (the compass's precision,
  a few degrees, beats the images' bearing, which GNSS metres off moves by up to ~15 deg at 5 m spacing), any other
  contradicted or missing heading the image evidence; else the direction of travel. A heading flagged only against the direction of travel is kept (and reported): a camera facing
  sideways or backwards disagrees with the direction of travel too.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable

import numpy as np

import matchers
from peng_geo.errors import UsageError
from peng_geo.fileio import resolve_inside
from peng_geo.geo import angle_diff_deg, wrap_deg, xy_bearing_deg
from peng_geo.graph.camera import NodeCamera, photo_camera
from solvers import estimate_relative_pose

if TYPE_CHECKING:
    from peng_geo.graph.model import CityGraph

HEADING_SOURCES = ("auto", "compass", "travel")
#: A heading further than this from its evidence is flagged (the issue's threshold: a flip, not compass noise).
DISAGREE_DEG = 90.0
#: A contradicted compass heading whose reverse is this close to the image evidence is taken as a flip.
FLIP_MATCH_DEG = 45.0
#: Fewer essential-matrix inliers than this and a pair gives no evidence (its translation direction is not reliable).
MIN_INLIERS = 30
#: Neighbours closer than this give no direction (a stationary burst: the translation is noise).
MIN_BASELINE_M = 1.0
#: Two votes for one image further apart than this: the one with more inliers wins (one of the pairs is bad).
VOTE_AGREEMENT_DEG = 30.0
#: How many following images of a sequence are tried as an image's partner before it is left without evidence.
MAX_PARTNERS = 3
#: An image none of whose sequence neighbours gives a pose tries the images this close, of any sequence.
NEARBY_RADIUS_M = 15.0
#: Evidence images are matched at this size (longest side): headings need degrees, not pixels.
EVIDENCE_RESIZE_PX = 800
#: Horizontal FOV assumed for evidence images without intrinsics: the direction of motion it gives moves by a few
#: degrees with a wrong FOV, far inside DISAGREE_DEG.
EVIDENCE_FOV_DEG = 70.0


@dataclass(frozen=True)
class PairMotion:
    """What one image pair says about its cameras' headings (degrees clockwise from north)."""

    i: int
    j: int
    heading_i_deg: float      # from the direction of j in i's frame and the GNSS bearing (absolute, GNSS-noisy)
    heading_j_deg: float
    relative_yaw_deg: float   # yaw_j - yaw_i from the relative rotation alone (precise, knows no north)
    inliers: int


@dataclass(frozen=True)
class ImageEvidence:
    """What the images say about N headings: ``heading_deg`` (N,) each image's absolute heading from its pairs'
    motion (NaN where none), and the ``pairs`` behind it (their relative yaws tie the compass headings together)."""

    heading_deg: np.ndarray
    pairs: tuple[PairMotion, ...] = ()

    @classmethod
    def none(cls, n: int) -> "ImageEvidence":
        return cls(np.full(n, np.nan))

    def to_dict(self) -> dict:
        return {"heading_deg": [None if not np.isfinite(v) else float(v) for v in self.heading_deg],
                "pairs": [asdict(p) for p in self.pairs]}

    @classmethod
    def from_dict(cls, d: dict) -> "ImageEvidence":
        return cls(np.array([np.nan if v is None else v for v in d["heading_deg"]], float),
                   tuple(PairMotion(**p) for p in d["pairs"]))


@dataclass(frozen=True)
class FlaggedStretch:
    """Consecutive images of one sequence whose heading disagrees with its evidence by more than DISAGREE_DEG."""

    sequence: int
    images: list[str]
    median_disagreement_deg: float
    against: str   # "images" or "travel": what the headings were compared with


@dataclass
class HeadingCheck:
    """The outcome of :func:`check_headings` for N images.

    Attributes:
        source: the ``heading_source`` applied.
        yaw_deg: (N,) the chosen yaw per image, NaN where nothing gives one.
        origin: (N,) where each chosen yaw came from: "compass", "reversed" (a flipped compass, turned back),
            "images", "travel" or "" (none).
        evidence_deg: (N,) the image-based heading, NaN where the images give none.
        disagreement_deg: (N,) |compass - evidence| where both exist, else NaN.
        flagged: (N,) bool, the compass heading judged wrong by more than DISAGREE_DEG (:func:`check_headings`).
        by_images: (N,) bool, flagged on the images' evidence (the rest: on the direction of travel alone).
        stretches: the flagged stretches.
        unchecked: compass headings with nothing to judge them by (no image pose, no direction of travel).
        by_relative: of the flagged, how many the relative rotations with their neighbours decided.
    """

    source: str
    yaw_deg: np.ndarray
    origin: np.ndarray
    evidence_deg: np.ndarray
    disagreement_deg: np.ndarray
    flagged: np.ndarray
    by_images: np.ndarray
    stretches: list[FlaggedStretch] = field(default_factory=list)
    unchecked: int = 0
    by_relative: int = 0

    @property
    def overridden(self) -> np.ndarray:
        """(N,) bool: flagged by the images themselves, the compass heading not used under ``auto``."""
        return self.flagged & self.by_images

    def decision(self) -> str:
        """One sentence: what was flagged and what the chosen source did with it."""
        n, by_images = int(self.flagged.sum()), int(self.overridden.sum())
        if not n:
            return f"heading source {self.source}: no compass heading disagrees with its evidence by > {DISAGREE_DEG:g} deg"
        head = (f"heading source {self.source}: {n} compass headings in {len(self.stretches)} stretch(es) disagree by "
                f"> {DISAGREE_DEG:g} deg ({by_images} with the images, {n - by_images} with the direction of travel "
                "only)")
        if self.source == "compass":
            return head + "; kept as given (--heading-source auto would replace those the images contradict)"
        if self.source == "travel":
            return head + "; not used (every yaw is the direction of travel)"
        kept = (f"; the {n - by_images} contradicted only by the direction of travel are kept (a camera facing "
                "sideways or backwards also disagrees with it)" if n - by_images else "")
        return (head + f"; the {by_images} the images contradict are not used: their yaw comes from the images (the "
                "compass reversed where the images say it is a flip)" + kept)

    def report(self) -> dict:
        """The JSON-able summary that goes into a build or refine report."""
        counts = {o: int((self.origin == o).sum()) for o in ("compass", "reversed", "images", "travel")}
        return {"heading_source": self.source, "compared": int(np.isfinite(self.disagreement_deg).sum()),
                "unchecked": self.unchecked,
                "with_image_evidence": int(np.isfinite(self.evidence_deg).sum()),
                "flagged_by_relative_rotation": self.by_relative,
                "flagged": int(self.flagged.sum()), "yaw_from": counts, "decision": self.decision(),
                "flagged_stretches": [asdict(s) for s in self.stretches]}


def check_source(heading_source: str) -> str:
    if heading_source not in HEADING_SOURCES:
        raise UsageError(f"{{name}} must be one of {list(HEADING_SOURCES)}, got {heading_source!r}",
                         argument="heading_source", flag="--heading-source")
    return heading_source


def relative_yaw_deg(R: np.ndarray) -> float:
    """yaw_j - yaw_i (degrees, clockwise) of camera j from camera i, ``x_j = R @ x_i + t``: the horizontal angle, in
    i's frame, of j's optical axis (``R^T e_z``, the third row of R)."""
    return float(np.degrees(np.arctan2(R[2, 0], R[2, 2])))


def motion_headings(R: np.ndarray, t: np.ndarray, bearing_ij_deg: float) -> tuple[float, float]:
    """The headings of cameras i and j implied by their relative pose and the bearing from i to j.

    Args:
        R, t: camera j from camera i, ``x_j = R @ x_i + t`` (3, 3), (3,) (any scale of t).
        bearing_ij_deg: the GNSS bearing from camera i's position to camera j's.

    Camera j's centre in camera i's frame is ``-R^T t``; its horizontal angle right of the optical axis,
    ``atan2(x, z)``, is where camera i sees j, so camera i faces ``bearing_ij - angle``. Likewise camera i's centre
    in camera j's frame is ``t``, seen from j at ``bearing_ij + 180``.
    """
    c_j = -R.T @ t
    angle_i = np.degrees(np.arctan2(c_j[0], c_j[2]))
    angle_j = np.degrees(np.arctan2(t[0], t[2]))
    return (float((bearing_ij_deg - angle_i) % 360.0), float((bearing_ij_deg + 180.0 - angle_j) % 360.0))


def partners(sequences: Iterable[list[int]], xy: np.ndarray, backwards: bool = False,
             max_tries: int = MAX_PARTNERS) -> list[tuple[int, list[int]]]:
    """Each image with the next (``backwards``: the previous) ``max_tries`` images of its sequence at least
    MIN_BASELINE_M away: the partners tried in turn until one gives a pose (the next photo may face elsewhere,
    e.g. across the street)."""
    out = []
    for seq in sequences:
        seq = list(seq)[::-1] if backwards else list(seq)
        for k, i in enumerate(seq):
            near = [j for j in seq[k + 1:] if np.linalg.norm(xy[j] - xy[i]) >= MIN_BASELINE_M][:max_tries]
            if near:
                out.append((i, near))
    return out


def nearby(members: list[int], xy: np.ndarray, radius_m: float = NEARBY_RADIUS_M,
           max_tries: int = 2 * MAX_PARTNERS) -> list[tuple[int, list[int]]]:
    """Each image with the nearest others (at least MIN_BASELINE_M, at most ``radius_m`` away), nearest first."""
    if len(members) < 2:
        return []
    pts = xy[members]
    out = []
    for k, i in enumerate(members):
        d = np.linalg.norm(pts - pts[k], axis=1)
        order = [members[j] for j in np.argsort(d) if MIN_BASELINE_M <= d[j] <= radius_m][:max_tries]
        if order:
            out.append((i, order))
    return out


def pair_motion(i: int, j: int, features: Callable[[int], "matchers.Features | None"],
                cameras: list[NodeCamera | None], xy: np.ndarray,
                matcher: matchers.FeatureMatcher) -> PairMotion | None:
    """The headings the pair of images i, j implies (None: too few inliers, or an image that cannot be read).
    ``features(k)``: image k's features, None when it cannot be read."""
    f_i, f_j = features(i), features(j)
    if f_i is None or f_j is None:
        return None
    m = matcher.match_features(f_i, f_j)
    if len(m.keypoints0) < MIN_INLIERS:
        return None
    cam_i = photo_camera(cameras[i], f_i.image_size, EVIDENCE_FOV_DEG)
    cam_j = photo_camera(cameras[j], f_j.image_size, EVIDENCE_FOV_DEG)
    rel = estimate_relative_pose(m.keypoints0, m.keypoints1, cam_i, cam_j, method="opencv-magsac", max_error_px=1.5,
                                 seed=0)
    if not rel.success or int(rel.inliers.sum()) < MIN_INLIERS:
        return None
    h_i, h_j = motion_headings(rel.pose.R, rel.pose.t, xy_bearing_deg(xy[j] - xy[i]))
    return PairMotion(i, j, h_i, h_j, relative_yaw_deg(rel.pose.R), int(rel.inliers.sum()))


def image_evidence(paths: list[Path], sequences: list[list[int]], xy: np.ndarray,
                   cameras: list[NodeCamera | None], progress: Callable | None = None) -> ImageEvidence:
    """Each image's heading from the images (N,), NaN where no pair gives one, and the pairs behind them.

    Args:
        paths: (N,) image files; xy: (N, 2) their positions (local metres, east/north); cameras: (N,) their
            metadata (intrinsics where known, else EVIDENCE_FOV_DEG is assumed); sequences: capture order.
        progress: wraps the list of images to pair (a progress bar), or None.

    Each image is paired with the first of its MAX_PARTNERS successors that gives a pose (failing that, of its
    predecessors, then of the images within NEARBY_RADIUS_M of any sequence); an image in two pairs (as the first
    and as a partner) gets two votes: their circular mean when they agree within VOTE_AGREEMENT_DEG, else the vote
    with more inliers (one pair looked at something that moved, or at a repeated facade). More votes: the two with
    most inliers.
    """
    matcher = matchers.get_matcher("sift", resize_max=EVIDENCE_RESIZE_PX, max_keypoints=2000)
    tried: set[tuple[int, int]] = set()
    found: list[PairMotion] = []
    _pair_up(partners(sequences, xy), paths, cameras, xy, matcher, tried, found, progress)
    # An image none of whose successors gave a pose (the last photos of a run facing one way) tries its
    # predecessors: few images, so no progress bar.
    _pair_up(_unpaired(partners(sequences, xy, backwards=True), found), paths, cameras, xy, matcher, tried, found)
    # Still alone (a photo of a facade its neighbours along the road do not face): the nearest images of any
    # sequence, a road crossing it or the pass the other way.
    members = sorted({i for seq in sequences for i in seq})
    _pair_up(_unpaired(nearby(members, xy), found), paths, cameras, xy, matcher, tried, found)
    votes: dict[int, list[tuple[float, int]]] = {}
    for m in found:
        votes.setdefault(m.i, []).append((m.heading_i_deg, m.inliers))
        votes.setdefault(m.j, []).append((m.heading_j_deg, m.inliers))
    out = np.full(len(paths), np.nan)
    for k, v in votes.items():
        out[k] = _combine(v)
    return ImageEvidence(out, tuple(found))


def _unpaired(plan: list[tuple[int, list[int]]], found: list[PairMotion]) -> list[tuple[int, list[int]]]:
    """The entries of ``plan`` whose image is in none of the pairs ``found``."""
    paired = {k for m in found for k in (m.i, m.j)}
    return [(i, near) for i, near in plan if i not in paired]


def _pair_up(plan: list[tuple[int, list[int]]], paths: list[Path], cameras: list[NodeCamera | None],
             xy: np.ndarray, matcher: matchers.FeatureMatcher, tried: set[tuple[int, int]],
             found: list[PairMotion], progress: Callable | None = None) -> None:
    """Pair each image of ``plan`` with the first of its partners that gives a pose (appended to ``found``); a pair
    already ``tried`` is not tried again."""
    last_use = {k: n for n, (i, near) in enumerate(plan) for k in (i, *near)}
    cache: dict[int, matchers.Features | None] = {}

    def features(k: int) -> matchers.Features | None:
        if k not in cache:
            try:
                cache[k] = matcher.extract(str(paths[k]))
            except Exception:   # an unreadable image is no evidence; the builder has already reported it
                cache[k] = None
        return cache[k]

    for n, (i, near) in enumerate(progress(plan) if progress else plan):
        for j in near:
            if (min(i, j), max(i, j)) in tried:
                continue
            tried.add((min(i, j), max(i, j)))
            motion = pair_motion(i, j, features, cameras, xy, matcher)
            if motion is not None:
                found.append(motion)
                break
        for k in [k for k in cache if last_use.get(k, -1) <= n]:   # each image extracted once, dropped when done
            cache.pop(k)


def _combine(votes: list[tuple[float, int]]) -> float:
    votes = sorted(votes, key=lambda v: -v[1])[:2]
    if len(votes) == 1 or angle_diff_deg(votes[0][0], votes[1][0]) > VOTE_AGREEMENT_DEG:
        return max(votes, key=lambda v: v[1])[0]
    a = np.radians([v[0] for v in votes])
    w = np.array([v[1] for v in votes], float)
    return float(np.degrees(np.arctan2((w * np.sin(a)).sum(), (w * np.cos(a)).sum())) % 360.0)


def check_headings(compass_deg: np.ndarray, travel_deg: np.ndarray, evidence: ImageEvidence,
                   sequences: list[list[int]], names: list[str], heading_source: str = "auto") -> HeadingCheck:
    """Judge each compass heading, flag the stretches that are wrong, and choose each yaw.

    Two kinds of image evidence, strongest first:

    * **relative rotations** (:func:`flip_labels`): a pair's images give ``yaw_j - yaw_i`` to a degree; where the
      two compass headings differ from it by more than DISAGREE_DEG exactly one of them is flipped. The pairs tie
      the images into groups whose flips are known relative to each other; which of a group's two labellings is
      true is decided by the images' absolute headings (motion and GNSS bearing: noisy by tens of degrees with
      phone GNSS, but a flip is 180), by weighted majority.
    * **motion alone**, for an image in no pair with a compass on both ends: flagged when its compass is more than
      DISAGREE_DEG from the heading its motion gives.

    Without image evidence a compass is compared with the direction of travel (flagged, never acted on under auto).

    Args:
        compass_deg: (N,) compass headings, NaN where an image has none.
        travel_deg: (N,) directions of travel, NaN where unknown (a lone image, a city graph).
        evidence: the images' evidence (:func:`image_evidence`; ``ImageEvidence.none(N)`` for none).
        sequences: the capture sequences (lists of image indices in capture order): stretches do not cross them.
        names: (N,) image names for the report.
        heading_source: one of HEADING_SOURCES.
    """
    check_source(heading_source)
    compass, travel = np.asarray(compass_deg, float), np.asarray(travel_deg, float)
    motion = np.asarray(evidence.heading_deg, float)
    labels = flip_labels(compass, motion, evidence.pairs)
    against = np.where(np.isfinite(motion), motion, travel)
    disagreement = np.where(np.isfinite(compass) & np.isfinite(against), angle_diff_deg(compass, against), np.nan)
    by_motion = np.nan_to_num(disagreement, nan=0.0) > DISAGREE_DEG
    flagged = np.where(labels >= 0, labels == 1, by_motion)
    by_images = flagged & ((labels >= 0) | np.isfinite(motion))
    yaw, origin = _choose(compass, travel, motion, flagged & by_images, labels == 1, heading_source)
    stretches = _stretches(flagged, disagreement, by_images, sequences, names)
    unchecked = int((np.isfinite(compass) & ~np.isfinite(against) & (labels < 0)).sum())
    return HeadingCheck(heading_source, yaw, origin, motion, disagreement, flagged, by_images, stretches, unchecked,
                        int((labels == 1).sum()))


#: Costs of the flip labelling (:func:`flip_labels`), in units of one image whose motion heading disagrees with its
#: label: breaking a pair's relative rotation costs this many such images (a relative rotation is good to a degree,
#: a phone-GNSS motion heading to tens), so a wrong pair in a chain is cut only when the images beyond it say so.
PAIR_COST = 3.0
#: ... and each flip a little (no evidence either way: the compass is believed).
FLIP_COST = 0.01


def flip_labels(compass: np.ndarray, motion: np.ndarray, pairs: Iterable[PairMotion]) -> np.ndarray:
    """(N,) int: 1 where a compass heading is flipped, 0 where it is not, -1 where no pair with a compass on both
    ends decides it. See :func:`check_headings`.

    Each pair with a compass on both ends says whether its two labels are equal (the compass difference agrees with
    the relative yaw within DISAGREE_DEG) or differ. The labelling minimises PAIR_COST per broken pair + 1 per image
    whose heading (compass, reversed where flipped) is more than DISAGREE_DEG from its motion heading + FLIP_COST
    per flip. The pairs, most inliers first, are first joined into a spanning forest (union-find keeping each
    image's flip relative to its tree's root; a pair contradicting its tree is left out); relative to those roots
    every kept pair asks for equal labels, so the minimum is one minimum s-t cut (networkx), exact."""
    import networkx as nx

    n = len(compass)
    parent, parity = list(range(n)), [0] * n

    def find(k: int) -> tuple[int, int]:
        p = 0
        while parent[k] != k:
            p ^= parity[k]
            k = parent[k]
        return k, p
    kept: list[tuple[int, int]] = []
    for pm in sorted(pairs, key=lambda q: -q.inliers):
        i, j = pm.i, pm.j
        if i == j or not (np.isfinite(compass[i]) and np.isfinite(compass[j])):
            continue
        odd = int(angle_diff_deg(compass[j] - compass[i], pm.relative_yaw_deg) > DISAGREE_DEG)
        (ri, pi), (rj, pj) = find(i), find(j)
        if ri != rj:
            parent[ri], parity[ri] = rj, pi ^ pj ^ odd
            kept.append((i, j))
        elif pi ^ pj == odd:
            kept.append((i, j))     # consistent with its tree: a second link, strengthening it
    linked = sorted({k for pair in kept for k in pair})
    labels = np.full(n, -1)
    if not linked:
        return labels
    rel = {k: find(k)[1] for k in linked}      # x_k = z_k xor rel[k]; kept pairs ask z_i == z_j
    g = nx.DiGraph()
    for k in linked:
        cost = [FLIP_COST * (b ^ rel[k]) for b in (0, 1)]     # cost of z_k = 0, 1
        if np.isfinite(motion[k]):
            for b in (0, 1):
                cost[b] += float(angle_diff_deg(compass[k] + 180.0 * (b ^ rel[k]), motion[k]) > DISAGREE_DEG)
        g.add_edge("s", k, capacity=cost[1])   # cut when k takes z = 1
        g.add_edge(k, "t", capacity=cost[0])   # cut when k takes z = 0
    for i, j in kept:
        for a, b in ((i, j), (j, i)):
            g.add_edge(a, b, capacity=g.get_edge_data(a, b, {"capacity": 0.0})["capacity"] + PAIR_COST)
    _, (source_side, _) = nx.minimum_cut(g, "s", "t")
    for k in linked:
        labels[k] = (0 if k in source_side else 1) ^ rel[k]
    return labels


def _choose(compass: np.ndarray, travel: np.ndarray, evidence: np.ndarray, contradicted: np.ndarray,
            flipped: np.ndarray, source: str) -> tuple[np.ndarray, np.ndarray]:
    """Each image's yaw and its origin, by the order of preference of ``source``. ``contradicted``: flagged on the
    images' evidence; ``flipped``: among them, known flips (relative rotations) that become the reversed compass."""
    # auto drops a compass heading only where the images contradict it: the direction of travel alone also
    # disagrees with a camera that faces sideways or backwards, which photos of a street often do.
    use_compass = np.isfinite(compass) & ((source == "compass") | ((source == "auto") & ~contradicted))
    if source == "travel":
        use_compass = np.isfinite(compass) & ~np.isfinite(travel)   # a lone image keeps its compass
    reversed_ = compass + 180.0
    near_reverse = angle_diff_deg(np.nan_to_num(reversed_), np.nan_to_num(evidence)) < FLIP_MATCH_DEG
    use_reversed = (~use_compass & np.isfinite(compass) & (source == "auto") & contradicted
                    & (flipped | (np.isfinite(evidence) & near_reverse)))
    use_images = ~use_compass & ~use_reversed & np.isfinite(evidence) & (source == "auto")
    use_travel = ~use_compass & ~use_reversed & ~use_images & np.isfinite(travel)
    yaw = np.full(len(compass), np.nan)
    origin = np.full(len(compass), "", dtype=object)
    for mask, values, name in ((use_compass, compass, "compass"), (use_reversed, reversed_, "reversed"),
                               (use_images, evidence, "images"), (use_travel, travel, "travel")):
        yaw[mask], origin[mask] = wrap_deg(values[mask]) % 360.0, name
    return yaw, origin.astype(str)


def _stretches(flagged: np.ndarray, disagreement: np.ndarray, by_images: np.ndarray, sequences: list[list[int]],
               names: list[str]) -> list[FlaggedStretch]:
    """Runs of flagged images along each sequence; an image in several sequences (a junction of a city graph)
    belongs to the first run that reaches it."""
    out, placed = [], set()
    for s, seq in enumerate(sequences):
        run: list[int] = []
        for i in list(seq) + [None]:
            if i is not None and flagged[i] and i not in placed:
                run.append(i)
                placed.add(i)
                continue
            if run:
                d = disagreement[run]
                out.append(FlaggedStretch(s, [names[k] for k in run],
                                          float(np.nanmedian(d)) if np.isfinite(d).any() else float("nan"),
                                          "images" if by_images[run].all() else "travel"))
                run = []
    return out


def graph_sequences(graph: CityGraph) -> list[list[int]]:
    """A city graph's sequences for the check: each edge's chain (u, secondary nodes, v), in order along the road."""
    return [[e.u, *e.secondary, e.v] for e in graph.edges]


def graph_evidence(graph: CityGraph, image_root: Path, progress: Callable | None = None) -> ImageEvidence:
    """:func:`image_evidence` for a city graph's photos (N,): along each edge's chain; nodes whose street image is
    missing, or a panorama (its yaw is a column, not a heading to check), give none."""
    paths = [resolve_inside(image_root, p, what=f"{image_root}: node {graph.node_ids[i]!r} street_image")
             if p is not None else Path("") for i, p in enumerate(graph.street_images)]
    photo = [p.is_file() and not _is_panorama(p) for p in paths]
    sequences = [[i for i in seq if photo[i]] for seq in graph_sequences(graph)]
    return image_evidence(paths, sequences, graph.xy, list(graph.cameras), progress)


def graph_heading_check(graph: CityGraph, evidence: ImageEvidence, heading_source: str = "auto") -> HeadingCheck:
    """:func:`check_headings` of a city graph's node yaws (its stored compass headings) against its photos'
    ``evidence`` (:func:`graph_evidence`).

    A graph keeps no capture order, so there is no direction of travel to fall back on (the photos of an edge may
    come from passes either way): a node is checked, and under ``auto`` replaced, only where its images give a pose.
    """
    return check_headings(np.asarray(graph.yaw_deg, float), np.full(graph.num_nodes, np.nan), evidence,
                          graph_sequences(graph), list(graph.node_ids), heading_source)


def _is_panorama(path: Path) -> bool:
    """An equirectangular panorama (2:1): a heading check of it makes no sense."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            w, h = im.size
    except Exception:
        return False
    return abs(w / h - 2.0) < 0.05


def warning_text(report: dict | None, where: Path) -> str | None:
    """The one-line warning naming a check's flagged stretches (the first three; all are in ``where``), or None."""
    if not report or not report.get("flagged"):
        return None
    stretches = report["flagged_stretches"]
    named = "; ".join(f"{s['images'][0]} .. {s['images'][-1]} ({len(s['images'])} images, "
                      f"{s['median_disagreement_deg']:.0f} deg off the {s['against']})" for s in stretches[:3])
    more = f"; and {len(stretches) - 3} more stretches" if len(stretches) > 3 else ""
    return f"compass: {report['decision']}: {named}{more} (all listed in {where})"
