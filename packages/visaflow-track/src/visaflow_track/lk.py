"""`lk`: OpenCV pyramidal Lucas-Kanade with a forward-backward check, occlusion recovery and re-seeding.

Per frame, points visible in the previous frame are tracked forward and back (Kalal et al. 2010):
a point stays visible when both passes converge, the round trip lands within `fb_threshold` px, it is
inside the frame and its patch still looks like the previous one (normalised cross-correlation >=
`ncc_threshold`). The backward pass runs only on the points the forward pass kept (LK tracks each point
on its own, so the result is the same), and with `fb_every=k` only on every k-th frame (the NCC check
still runs on every frame). A lost point moves with the median motion of its nearest visible neighbours and is
re-acquired when a search around that estimate finds its last visible appearance again.
Slow points first (`slow_max_level`, `slow_speed`): a point that moved at most `slow_speed` px in its last tracked
step is tracked with the pyramid levels 0..`slow_max_level` only (one level by default: no pyramid), since a
coarse level cannot help a motion that small; whatever fails any check there, and every point that moved more (or
whose motion is not known: the first step, after a loss), is tracked with the full 0..`max_level` pyramid, giving
exactly what that point would get without the option. `slow_max_level >= max_level` turns it off.
Still points (`skip_still`, with `slow_max_level=0`): a slow point whose neighbourhood (the LK window, its derivative
and interpolation support and the NCC patch) is pixel-identical in the previous and the current frame, and whose
position is known to pass LK's eigenvalue test in the previous frame (its last step ran the backward check, or it was
still then), is not tracked: one-level LK on identical windows returns the start point, the round trip is 0 px and the
patches are equal, so the result is that point, visible, exactly as tracking it would give. Likewise a lost point
is not searched for again while it stays where its last search failed and that region is unchanged. Rendered scenes
leave most points still (97 % of a playtable frame's pixels equal the frame before). With
`reseed=True` a point lost for `reseed_after` frames is moved to a fresh corner inside the convex hull
of its visible neighbours (the entity's last known region), so an entity keeps its point density.
State is the previous grey frame plus O(N) arrays: memory does not grow with video length.
"""

from __future__ import annotations

import cv2
import numpy as np

from visaflow_track.base import QuerySession, StreamingTracker


def _gray(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)


def _patches(image: np.ndarray, centers: np.ndarray, size: int) -> np.ndarray:
    """Bilinear patches float32 (M, size, size) of image float32 (H, W) centred on centers (M, 2) (x, y)."""
    d = np.arange(size, dtype=np.float32) - (size - 1) / 2
    mx = np.empty((len(centers), size, size), np.float32)
    my = np.empty((len(centers), size, size), np.float32)
    mx[...] = centers[:, 0, None, None].astype(np.float32) + d[None, None, :]
    my[...] = centers[:, 1, None, None].astype(np.float32) + d[None, :, None]
    out = cv2.remap(image, mx.reshape(-1, size), my.reshape(-1, size), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(centers), size, size)


def _ncc(a: np.ndarray, b: np.ndarray, min_std: float = 2.0) -> np.ndarray:
    """Normalised cross-correlation (M,) of patches (M, p, p); textureless pairs score 1 (no evidence)."""
    a = a.reshape(len(a), -1) - a.reshape(len(a), -1).mean(1, keepdims=True)
    b = b.reshape(len(b), -1) - b.reshape(len(b), -1).mean(1, keepdims=True)
    sa, sb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    flat = (sa < min_std * np.sqrt(a.shape[1])) | (sb < min_std * np.sqrt(b.shape[1]))
    score = (a * b).sum(1) / np.maximum(sa * sb, 1e-6)
    return np.where(flat, 1.0, score)


def _knn(queries: np.ndarray, refs: np.ndarray, k: int, block: int = 512) -> np.ndarray:
    """Indices (M, k') of the k nearest refs (R, 2) to each query (M, 2), k' = min(k, R); O(block * R) memory."""
    k = min(k, len(refs))
    out = np.empty((len(queries), k), np.int64)
    for i in range(0, len(queries), block):
        q = queries[i:i + block]
        d = (q[:, None, 0] - refs[None, :, 0]) ** 2 + (q[:, None, 1] - refs[None, :, 1]) ** 2
        out[i:i + block] = np.argpartition(d, k - 1, axis=1)[:, :k]
    return out


def _median(x: np.ndarray) -> np.ndarray:
    """np.median(x, axis=1) of x (M, k, 2), bit for bit (the mean of the two middle values for even k), without
    np.median's per-call overhead."""
    s, k = np.sort(x, axis=1), x.shape[1]
    return s[:, k // 2] if k % 2 else s[:, k // 2 - 1: k // 2 + 1].mean(axis=1)


class LKSession(QuerySession):
    """Streaming Lucas-Kanade session; see the module docstring for the rules."""

    def __init__(self, tracker: LKTracker, frame: np.ndarray, queries: np.ndarray):
        super().__init__(frame, queries)
        self.cfg = tracker
        self._prev = _gray(frame)
        self._prev_f = self._prev.astype(np.float32)  # what the patches sample
        n = len(self.points)
        p = tracker.template_size
        self._templates = np.zeros((n, p, p), np.float32)
        self._textured = np.zeros(n, bool)
        self._lost_frames = np.zeros(n, np.int64)
        self._speed = np.full(n, np.inf, np.float32)  # px moved in the last tracked step (inf: not known)
        self._eig_ok = np.zeros(n, bool)  # the position passes LK's level-0 eigenvalue test in self._prev
        self._failed = np.zeros(n, bool)  # lost, and its search at this position in self._prev failed
        self.reseeded = 0
        self.still_steps = self.searches_skipped = 0  # point-steps that skip_still did not track / search

    def _lk(self, a: np.ndarray, b: np.ndarray, pts: np.ndarray, level: int) -> tuple[np.ndarray, np.ndarray]:
        """Pyramidal LK (pyramid levels 0..level) of pts (M, 2) from grey a to grey b -> (new points (M, 2),
        converged bool (M,))."""
        cfg = self.cfg
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(
            a, b, np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2), None,
            winSize=(cfg.win_size, cfg.win_size), maxLevel=level,
            criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, cfg.max_iters, cfg.eps),
        )
        return nxt.reshape(-1, 2), status.reshape(-1).astype(bool)

    def _checked(self, gray: np.ndarray, gray_f: np.ndarray, p0: np.ndarray, level: int
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Track p0 (M, 2) from the previous frame into gray (uint8; gray_f: float32) with pyramid levels 0..level
        -> (p1 (M, 2), kept bool (M,)): converged, inside the frame, back within fb_threshold (on fb_every frames)
        and NCC >= ncc_threshold."""
        cfg = self.cfg
        p1, ok = self._lk(self._prev, gray, p0, level)
        ok &= self._inside(p1)
        if ok.any() and self.t % cfg.fb_every == 0:
            p0b, ok2 = self._lk(gray, self._prev, p1[ok], level)
            ok[ok] = ok2 & (np.linalg.norm(p0b - p0[ok], axis=1) < cfg.fb_threshold)
        if ok.any():
            s = cfg.template_size
            ok[ok] = _ncc(_patches(self._prev_f, p0[ok], s), _patches(gray_f, p1[ok], s)) >= cfg.ncc_threshold
        return p1, ok

    def _unchanged(self, changed: np.ndarray, pts: np.ndarray, radius: int) -> np.ndarray:
        """bool (M,): pts (M, 2) with no changed pixel within `radius` px of floor(p); changed: the integral (H+1, W+1)
        of the pixels that differ between self._prev and the current frame."""
        h, w = self.shape
        xy = np.floor(pts).astype(np.int64)
        (x0, y0), (x1, y1) = np.clip(xy - radius, 0, (w, h)).T, np.clip(xy + radius + 1, 0, (w, h)).T
        return changed[y1, x1] - changed[y0, x1] - changed[y1, x0] + changed[y0, x0] == 0

    def _inside(self, pts: np.ndarray) -> np.ndarray:
        h, w = self.shape
        return (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """frame uint8 (H, W, 3) -> (points float32 (N, 2), visible bool (N,))."""
        cfg = self.cfg
        gray = _gray(self._next_frame(frame))
        gray_f = gray.astype(np.float32)
        changed = cv2.integral((gray != self._prev).view(np.uint8)) if cfg.skip_still else None
        prev_pts = self.points.copy()
        tracked = np.zeros(len(prev_pts), bool)
        idx = np.flatnonzero(self.visible)
        if idx.size:
            p0 = prev_pts[idx]
            p1, ok = np.empty_like(p0), np.zeros(len(p0), bool)
            slow = self._speed[idx] <= cfg.slow_speed
            still = np.zeros(len(p0), bool)
            if cfg.skip_still and cfg.slow_max_level == 0 < cfg.max_level:
                # OpenCV's LK works on p - (win-1)/2 and adds it back: p must come back exactly (float32)
                half = np.float32((cfg.win_size - 1) / 2)
                cand = np.flatnonzero(slow & self._eig_ok[idx] & ((p0 - half) + half == p0).all(axis=1))
                still[cand] = self._unchanged(changed, p0[cand], max(cfg.win_size, cfg.template_size) // 2 + 3)
                p1[still], ok[still] = p0[still], True
                self.still_steps += int(still.sum())
                slow &= ~still
            if cfg.slow_max_level < cfg.max_level and slow.any():
                p1[slow], ok[slow] = self._checked(gray, gray_f, p0[slow], cfg.slow_max_level)
            rest = np.flatnonzero(~ok)  # the fast points, and what the shallow pyramid lost, get the full one
            if rest.size:
                p1[rest], ok[rest] = self._checked(gray, gray_f, p0[rest], cfg.max_level)
            self._speed[idx] = np.where(ok, np.linalg.norm(p1 - p0, axis=1), np.inf)
            # a backward pass from p1 in gray passed the eigenvalue test there; a still point's window is unchanged
            self._eig_ok[idx] = ok & (still | (self.t % cfg.fb_every == 0))
            self.points[idx[ok]] = p1[ok]
            tracked[idx[ok]] = True
            lost_now = idx[~ok]
            if lost_now.size:  # remember how the point looked when last seen
                self._templates[lost_now] = _patches(self._prev_f, prev_pts[lost_now], cfg.template_size)
                self._textured[lost_now] = self._templates[lost_now].std(axis=(1, 2)) >= cfg.min_texture
                self._lost_frames[lost_now] = 0
                self._failed[lost_now] = False
        lost = np.flatnonzero(self.active & ~tracked)
        if lost.size:
            before = self.points[lost].copy()
            self.points[lost] += self._lost_motion(prev_pts, lost, np.flatnonzero(tracked))
            self._failed[lost] &= (self.points[lost] == before).all(axis=1)
            self._lost_frames[lost] += 1
            back = self._reacquire(gray_f, lost, changed)
            tracked[back] = True
            self._lost_frames[back] = 0
            if cfg.reseed:
                tracked |= self._reseed(gray, np.setdiff1d(lost, back), tracked)
        self.visible = tracked
        self._activate()
        self._prev, self._prev_f = gray, gray_f
        return self._output()

    def _lost_motion(self, prev_pts: np.ndarray, lost: np.ndarray, good: np.ndarray) -> np.ndarray:
        """Displacement float32 (L, 2) for lost points: the median motion of their nearest tracked points."""
        if good.size == 0:
            return np.zeros((len(lost), 2), np.float32)
        nb = good[_knn(prev_pts[lost], prev_pts[good], self.cfg.neighbours)]
        return _median(self.points[nb] - prev_pts[nb]).astype(np.float32)

    def _reacquire(self, gray_f: np.ndarray, lost: np.ndarray, changed: np.ndarray | None) -> np.ndarray:
        """Indices of lost points whose last visible appearance is found again near their estimate (with skip_still,
        a point whose search failed at the same position in an identical region is not searched again)."""
        cfg = self.cfg
        r, s = cfg.search_radius, cfg.template_size
        cand = lost[self._textured[lost] & self._inside(self.points[lost])]
        if changed is not None:
            known = np.flatnonzero(self._failed[cand])
            known = known[self._unchanged(changed, self.points[cand[known]], (s + 2 * r) // 2 + 2)]
            cand = np.delete(cand, known)
            self.searches_skipped += len(known)
        if cand.size == 0:
            return cand
        regions = _patches(gray_f, self.points[cand], s + 2 * r)
        found = np.zeros(len(cand), bool)
        for j, i in enumerate(cand):
            score = cv2.matchTemplate(regions[j], self._templates[i], cv2.TM_CCOEFF_NORMED)
            _, best, _, (bx, by) = cv2.minMaxLoc(score)
            if best < cfg.reacquire_threshold:
                continue
            offset = np.array([bx - r, by - r], np.float32)
            if 0 < bx < 2 * r:  # a parabola through the peak and its neighbours: sub-pixel offset
                lo, hi = score[by, bx - 1], score[by, bx + 1]
                offset[0] += 0.5 * (lo - hi) / min(lo - 2 * best + hi, -1e-6)
            if 0 < by < 2 * r:
                lo, hi = score[by - 1, bx], score[by + 1, bx]
                offset[1] += 0.5 * (lo - hi) / min(lo - 2 * best + hi, -1e-6)
            new = self.points[i] + offset
            if self._inside(new[None])[0]:
                self.points[i] = new
                found[j] = True
        self._failed[cand] = ~found
        return cand[found]

    def _reseed(self, gray: np.ndarray, lost: np.ndarray, tracked: np.ndarray) -> np.ndarray:
        """Move long-lost points to fresh corners inside their visible neighbours' hull; bool (N,) reseeded."""
        cfg = self.cfg
        out = np.zeros(len(self.points), bool)
        lost = lost[self._lost_frames[lost] >= cfg.reseed_after]
        good = np.flatnonzero(tracked)
        if lost.size == 0 or good.size < 3:
            return out
        nb = good[_knn(self.points[lost], self.points[good], cfg.neighbours)]
        hulls = [cv2.convexHull(self.points[row].reshape(-1, 1, 2)) for row in nb]
        mask = np.zeros(self.shape, np.uint8)
        for hull in hulls:
            cv2.fillConvexPoly(mask, np.round(hull).astype(np.int32), 255)
        corners = cv2.goodFeaturesToTrack(gray, maxCorners=4 * len(lost) + 16, qualityLevel=0.01,
                                          minDistance=cfg.min_distance, mask=mask)
        if corners is None:
            return out
        corners = corners.reshape(-1, 2)
        taken = self.points[tracked]
        free = np.ones(len(corners), bool)
        if len(taken):
            free = ((corners[:, None] - taken[None]) ** 2).sum(-1).min(1) >= cfg.min_distance ** 2
        for i, hull in zip(lost, hulls):
            inside = free & np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in corners])
            if not inside.any():
                continue
            options = np.flatnonzero(inside)
            pick = options[np.argmin(((corners[options] - self.points[i]) ** 2).sum(-1))]
            self.points[i] = corners[pick]
            free[pick] = False
            out[i] = True
            self._lost_frames[i] = 0
            self.reseeded += 1
        return out


class LKTracker(StreamingTracker):
    """OpenCV pyramidal Lucas-Kanade point tracker (CPU, no weights).

    win_size/max_level/max_iters/eps: cv2.calcOpticalFlowPyrLK settings; fb_threshold: px round-trip
    error; ncc_threshold: patch similarity (template_size px patches) to stay visible frame to frame;
    fb_every: the forward-backward check on every k-th frame (1: every frame); slow_max_level / slow_speed px:
    points that moved at most slow_speed px in their last step try pyramid levels 0..slow_max_level first;
    skip_still: with slow_max_level=0, slow points whose neighbourhood did not change keep their position untracked,
    and a lost point is not searched for again where its search failed and the region did not change (the same
    results as tracking and searching);
    reacquire_threshold / search_radius px / min_texture (patch std): re-acquiring lost points;
    neighbours: moves lost points and spans the re-seeding hull; reseed / reseed_after / min_distance
    px: re-seeding (off by default: a re-seeded point is a new physical point).
    """

    name = "lk"

    def __init__(self, win_size: int = 15, max_level: int = 3, max_iters: int = 30, eps: float = 0.01,
                 fb_threshold: float = 1.0, ncc_threshold: float = 0.7, reacquire_threshold: float = 0.9,
                 template_size: int = 9, min_texture: float = 4.0, search_radius: int = 6, neighbours: int = 8,
                 reseed: bool = False, reseed_after: int = 3, min_distance: float = 3.0, fb_every: int = 1,
                 slow_max_level: int = 0, slow_speed: float = 2.0, skip_still: bool = True):
        if win_size < 3 or win_size % 2 == 0:
            raise ValueError(f"win_size must be an odd number >= 3, got {win_size}")
        if template_size < 3 or template_size % 2 == 0:
            raise ValueError(f"template_size must be an odd number >= 3, got {template_size}")
        if fb_threshold <= 0 or not 0 < ncc_threshold <= 1 or not 0 < reacquire_threshold <= 1:
            raise ValueError("fb_threshold must be > 0 px; ncc_threshold and reacquire_threshold in (0, 1]")
        if min(max_level, slow_max_level) < 0 or min(search_radius, neighbours, reseed_after, fb_every) < 1:
            raise ValueError("max_level >= 0, slow_max_level >= 0, search_radius >= 1, neighbours >= 1, "
                             "reseed_after >= 1 and fb_every >= 1 are required")
        if not slow_speed >= 0:
            raise ValueError(f"slow_speed must be >= 0 px, got {slow_speed}")
        self.win_size, self.max_level, self.max_iters, self.eps = int(win_size), int(max_level), int(max_iters), float(eps)
        self.fb_threshold, self.ncc_threshold = float(fb_threshold), float(ncc_threshold)
        self.reacquire_threshold = float(reacquire_threshold)
        self.template_size, self.min_texture = int(template_size), float(min_texture)
        self.search_radius, self.neighbours = int(search_radius), int(neighbours)
        self.reseed, self.reseed_after, self.min_distance = bool(reseed), int(reseed_after), float(min_distance)
        self.fb_every, self.slow_max_level, self.slow_speed = int(fb_every), int(slow_max_level), float(slow_speed)
        self.skip_still = bool(skip_still)

    def start(self, frame: np.ndarray, queries: np.ndarray) -> LKSession:
        """First frame uint8 (H, W, 3), queries (N, 3) (t, x, y) -> a session with .step(frame)."""
        return LKSession(self, frame, queries)

    def _meta(self, session: LKSession) -> dict:
        return {"tracker": self.name, "reseeded": session.reseeded, "still_steps": session.still_steps,
                "searches_skipped": session.searches_skipped}
