"""Finger detection and finger-based initialization on depth rendered from the sphere model.

Frames: ``render_spheres`` of ``model(theta)`` at 320x240 with the MSRA camera, then ``observe``.  The
thresholds are set below what was measured on these seeded frames (numbers in each test), with room
for the sphere table and the segmentation to keep moving: both changed while this was written.
"""
import numpy as np
import pytest
import torch

from torchhand.baselines.sphere_render import render_spheres
from torchhand.detect import (FingerConfig, InitConfig, StraightFingerKinematics, block_size, detect_fingers,
                              init_from_fingers, init_hypotheses, reference_finger)
from torchhand.detect.fingers import (_CSR, _densest_sector_fraction, _downsample, _geodesic, _graph,
                                      _grow_segment, _growth_reach)
from torchhand.detect.init_pose import _FREE, _kinematics, enumerate_assignments
from torchhand.eval.metrics import joint_error
from torchhand.model.hand import HandModel
from torchhand.model.layout import FINGERS, TIP_JOINTS, finger_slice
from torchhand.sensing.camera import Camera
from torchhand.sensing.observation import observe

CAM = Camera.msra()
TIP_MM = 15.0  # a detection is right within 15 mm of a ground-truth tip


pytestmark = pytest.mark.usefixtures("one_thread")


def render(model, theta, margin=30):
    """theta (26,) -> (depth (240, 320), joints (21, 3)); renders only the hand's box (fast)."""
    theta = torch.as_tensor(theta, dtype=torch.float32).reshape(1, 26)
    with torch.no_grad():
        c, j = model(theta)
        uv = CAM.project(c[0])
        u0, v0 = max(int(uv[:, 0].min()) - margin, 0), max(int(uv[:, 1].min()) - margin, 0)
        u1, v1 = min(int(uv[:, 0].max()) + margin, CAM.width), min(int(uv[:, 1].max()) + margin, CAM.height)
        d = torch.zeros(CAM.height, CAM.width)
        d[v0:v1, u0:u1] = render_spheres(c, model.radii, CAM, (u0, v0, u1, v1))[0]
    return d, j[0]


def open_hands(model, n, seed, rot=0.3):
    """n open-hand poses: fingers extended and spread, thumb out in the palm plane, palm towards the camera
    turned by up to ``rot`` rad about each axis, 300-450 mm away."""
    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g)  # noqa: E731
    th = torch.zeros(n, 26)
    th[:, 2] = 300 + 150 * u(n)
    th[:, 0] = (u(n) - 0.5) * 0.2 * th[:, 2]
    th[:, 1] = th[:, 2] * (0.3 * u(n) - 0.025)  # keeps the raised fingers inside the image
    th[:, 3:6] = (2 * u(n, 3) - 1) * rot
    spread = torch.tensor([0.25, 0.05, -0.12, -0.35, 0.0])
    for f in range(5):
        th[:, 6 + 4 * f] = spread[f] + 0.1 * (u(n) - 0.5)
        th[:, 7 + 4 * f] = 0.15 * u(n)
        th[:, 8 + 4 * f] = 0.1 * u(n)
        th[:, 9 + 4 * f] = 0.1 * u(n)
    th[:, 22] = -0.6 + 0.4 * u(n)  # thumb abduction < 0 brings it into the palm plane
    return model.clamp(th)


def curl(theta, fingers):
    """Copy of theta (N, 26) with ``fingers`` (FINGERS indices) curled into the palm."""
    th = theta.clone()
    for f in fingers:
        th[:, 7 + 4 * f], th[:, 8 + 4 * f], th[:, 9 + 4 * f] = 1.3, 1.5, 1.0
    return th


def pointing(model, depth=380.0, tilt=0.0, others_curled=True):
    """Index finger pointing at the camera (MCP flexed 90 deg - tilt, palm facing the camera), its MCP
    on the optical axis; the other fingers curled into a fist or extended."""
    th = torch.zeros(26)
    th[2] = depth
    th[6:22:4] = torch.tensor([0.1, 0.05, -0.1, -0.3])
    th[7] = 1.57 - tilt
    if others_curled:
        for f in (1, 2, 3):
            th[7 + 4 * f], th[8 + 4 * f], th[9 + 4 * f] = 1.3, 1.5, 1.0
        th[22:25] = torch.tensor([0.3, 0.6, 0.8])
    else:
        th[22] = -0.5
    th = model.clamp(th)
    with torch.no_grad():
        mcp = model.joints(th[None])[0, 1]
    th[:2] -= mcp[:2]
    return th


@pytest.fixture(scope="module")
def cfg(model):
    return FingerConfig.from_model(model)


@pytest.fixture(scope="module")
def open_frames(model):
    """24 open-hand frames: (observation, joints)."""
    return [(observe(d, CAM), j) for d, j in (render(model, th) for th in open_hands(model, 24, seed=11))]


def match(fingers, joints):
    """Greedy matching of detections to ground-truth tips: (true positives, false positives, hit fingers)."""
    tips = joints[list(TIP_JOINTS)].numpy()
    hit, tp, fp = set(), 0, 0
    for f in fingers:
        e = np.linalg.norm(tips - f.tip, axis=1)
        i = int(e.argmin())
        if e[i] < TIP_MM and i not in hit:
            hit.add(i)
            tp += 1
        else:
            fp += 1
    return tp, fp, hit


# --- reference finger and helpers ---------------------------------------------------------------------------
def test_reference_finger_defaults_follow_the_model():
    length, width = reference_finger(HandModel())
    d = FingerConfig()
    assert d.finger_length_mm == pytest.approx(length, rel=0.1)
    assert d.finger_width_mm == pytest.approx(width, rel=0.1)
    big = FingerConfig.from_model(HandModel(scale=1.1))
    assert big.finger_length_mm == pytest.approx(1.1 * length, rel=1e-4)


def _mask_graphs(frames, cfg):
    """(mask-metric graph, flat pixel ids, mm^2 per node) of each observation's downsampled hand."""
    for obs, _ in frames:
        grid = _downsample(obs.depth.numpy(), obs.camera, obs.crop, block_size(obs, cfg))
        g, _, flat = _graph(grid, False, cfg.depth_jump_mm)
        z = grid.points.reshape(-1, 3)[flat, 2]
        yield g, flat, (z / grid.camera.fx) * (z / grid.camera.fy)


def test_segment_growth_on_a_truncated_geodesic_map_is_exact_or_asks_for_more(open_frames, cfg):
    """The XY rounds search each geodesic map only as far as they must (``known``); the growth must then
    either give exactly what the full map gives or return None (and the caller searches further)."""
    rng = np.random.default_rng(0)
    answered = refused = 0
    for g, flat, area in _mask_graphs(open_frames[:8], cfg):
        for src in rng.choice(flat.size, 6, replace=False):
            full = _grow_segment(_geodesic(g, int(src), limit=_growth_reach(cfg)), area, cfg)
            for known in (5.0, 10.0, 15.0, 40.0, 70.0, 100.0):
                got = _grow_segment(_geodesic(g, int(src), limit=known), area, cfg, known)
                if got is None:
                    refused += 1
                else:
                    answered += 1
                    assert got == full
    # both branches ran (measured: 204 answered, 84 refused)
    assert answered > 50 and refused > 20


def test_compiled_growth_test_is_the_histogram_it_replaced(open_frames, cfg):
    """``first_wide`` (numba) against the numpy histogram form of the growth test it replaced, on real
    geodesic maps with and without a limit: the same first wide window in every case."""
    from torchhand.detect._geodesic_kernel import first_wide

    L, W = cfg.finger_length_mm, cfg.finger_width_mm
    band = max(cfg.band * L, 2.0)
    nb, nband = int(np.ceil(cfg.max_grow * L + band)) + 1, int(round(band))
    found = checked = 0
    for g, flat, area in _mask_graphs(open_frames[:8], cfg):
        for src in range(0, flat.size, 37):
            for limit in (np.inf, 30.0):
                gk = _geodesic(g, src, limit)
                near = gk < nb
                hist = np.bincount(gk[near].astype(np.int64), weights=area[near], minlength=nb)[:nb]
                cum = np.concatenate([[0.0], np.cumsum(hist)])
                r = np.arange(nband, nb + 1)
                over = np.flatnonzero((cum[r] - cum[r - nband]) / nband > cfg.stop_width * W)
                want = int(r[over[0]]) if over.size else -1
                assert first_wide(gk, area, 1.0, nb, nband, cfg.stop_width * W) == want
                found += want >= 0
                checked += 1
    assert found > 100 and checked - found >= 10  # both outcomes occur (measured: 478 of 498 stop)


def test_compiled_geodesic_is_scipys_dijkstra_bitwise(open_frames, cfg):
    """``_geodesic`` (numba, indexed heap) against scipy's Dijkstra, which it replaced: equal to the last
    bit on both metrics' graphs of real frames (the mask graph itself compiled, and bitwise its array form), from many sources, with and without a limit (the
    minimum over settled neighbours does not depend on the heap or on ties), and on a random graph with
    unreachable nodes and repeated weights (ties everywhere)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    checked = 0
    for obs, _ in open_frames[:6]:
        grid = _downsample(obs.depth.numpy(), obs.camera, obs.crop, block_size(obs, cfg))
        for surface in (False, True):
            g, ids, flat = _graph(grid, surface, cfg.depth_jump_mm)
            ref = _graph(grid, surface, cfg.depth_jump_mm, compiled=False)  # the array form
            assert all(np.array_equal(a, b) for a, b in zip(g + (ids, flat), ref[0] + ref[1:]))
            assert g.indptr.dtype == g.indices.dtype == np.int32 and g.data.dtype == np.float64
            sp = csr_matrix((g.data, g.indices, g.indptr), shape=(flat.size, flat.size))
            for src in range(0, flat.size, max(flat.size // 15, 1)):
                for limit in (np.inf, 20.0, 60.0):
                    want = dijkstra(sp, directed=True, indices=src, limit=limit)
                    assert np.array_equal(_geodesic(g, src, limit), want)
                    checked += 1
    rng = np.random.default_rng(1)
    n = 400
    rows = rng.integers(0, n - 50, 3000)  # the last 50 nodes have no out-edges,
    cols = rng.integers(0, n - 20, 3000)  # the last 20 no in-edges (unreachable)
    w = rng.choice([0.5, 1.0, 1.5], 3000)
    g = csr_matrix((w, (rows, cols)), shape=(n, n))
    g.sum_duplicates()
    csr = _CSR(g.indptr.astype(np.int32), g.indices.astype(np.int32), g.data)
    for src in range(0, n, 20):
        for limit in (np.inf, 2.0):
            want = dijkstra(g, directed=True, indices=src, limit=limit)
            assert np.array_equal(_geodesic(csr, src, limit), want)
            checked += 1
    assert np.isinf(_geodesic(csr, 0)).any() and checked > 300


def test_xy_round_helpers_are_the_numpy_calls_they_replaced(open_frames, cfg):
    """The XY round's helpers against the numpy calls they replaced, bitwise: the segment selection
    (``segment_pixels``) on real geodesic maps with random claimed pixels and cuts (both outcomes occur);
    the float32 means (``_mean0``), PCA (``_pca_direction``, numpy's eigh kernel) and trim off the axis
    (``near_axis``) on random point sets of 4-300 points; the length, width areas and claim of random
    segments (``segment_extent``, ``claim``)."""
    from torchhand.detect._geodesic_kernel import claim, near_axis, segment_extent, segment_pixels
    from torchhand.detect.fingers import _mean0, _pca_direction

    rng = np.random.default_rng(3)
    kept = dropped = 0
    for g, flat, _ in _mask_graphs(open_frames[:6], cfg):
        for src in range(0, flat.size, 53):
            gk = _geodesic(g, src)
            fin = np.sort(gk[np.isfinite(gk)])
            for cut in (5.0, float(fin[fin.size // 3]), 90.0):  # the middle one ties a node's distance
                taken = rng.random(flat.size) < rng.choice([0.0, 0.2, 0.9])
                cand = np.flatnonzero(gk < cut)
                claimed = taken[cand]
                idx = cand[~claimed]
                want = cand.size < 4 or np.count_nonzero(claimed) / cand.size > cfg.max_overlap or idx.size < 4
                status, got, tip = segment_pixels(gk, cut, taken, cfg.max_overlap, cfg.tip_window_mm)
                assert bool(status) == want
                if not want:
                    assert np.array_equal(got, idx) and np.array_equal(tip, idx[gk[idx] < cfg.tip_window_mm])
                kept += not want
                dropped += want
    assert kept > 20 and dropped > 20
    for _ in range(300):
        pts = (rng.normal(size=(int(rng.integers(4, 300)), 3)) * [10, 30, 5] + [0, 0, 350]).astype(np.float32)
        mu = _mean0(pts)
        assert mu.dtype == np.float32 and np.array_equal(mu, pts.mean(0))
        off = pts - mu
        towards = off[0]
        _, vecs = np.linalg.eigh(off.T @ off)
        d = vecs[:, -1]
        want = d if d @ towards >= 0 else -d
        got = _pca_direction(off, towards)
        # the products downstream see the same vector: values, dtype and (strided) layout
        assert np.array_equal(got, want) and got.strides == want.strides
        assert np.array_equal(off @ got, off @ want)
        # the trim off the axis, at a bound some offsets reach exactly
        along = off @ got
        full = (off * off).sum(1) - along * along
        trim2 = np.float32(np.sort(full)[len(full) // 2])
        keep, every = near_axis(off, along, trim2)
        assert np.array_equal(keep, full <= trim2) and every == (full <= trim2).all() and not every
    # the segment's length and width areas, and its claim
    area = rng.random(500).astype(np.float32)
    for _ in range(200):
        gk = np.where(rng.random(500) < 0.1, np.inf, rng.random(500) * 80)
        idx = np.sort(rng.choice(np.flatnonzero(np.isfinite(gk)), int(rng.integers(4, 200)), replace=False))
        length, cap, wide = segment_extent(gk, idx, area, 7.3)
        assert length == gk[idx].max() and cap == min(7.3, 0.5 * gk[idx].max())
        assert np.array_equal(wide, area[idx][gk[idx] >= cap]) and wide.sum() == area[idx][gk[idx] >= cap].sum()
        taken, flat = rng.random(500) < 0.3, np.sort(rng.choice(2000, 500, replace=False))
        want_taken, want_mask = taken.copy(), np.zeros(2000, bool)
        want_taken[idx], want_mask[flat[idx]] = True, True
        assert np.array_equal(claim(taken, idx, flat, 2000), want_mask) and np.array_equal(taken, want_taken)


def test_compiled_block_depth_is_the_array_form_it_replaced(open_frames, cfg):
    """``block_depth`` (numba) against the numpy form it replaced in ``_downsample``, bitwise: mask, depth
    and back-projected points of the open-hand frames' crops (signed zeros included), and of random block
    means with half-covered blocks."""
    import cv2

    from torchhand.detect._geodesic_kernel import block_depth

    def numpy_form(total, frac, u0, v0, fx, fy):
        mask = frac >= 0.5
        z = np.where(mask, total / np.maximum(frac, 1e-6), 0.0).astype(np.float32)
        x = (np.arange(z.shape[1], dtype=np.float32) + u0) / fx
        y = (np.arange(z.shape[0], dtype=np.float32) + v0) / fy
        return mask, z, np.stack([x[None, :] * z, y[:, None] * z, z], axis=-1)

    rng = np.random.default_rng(6)
    cases = []
    for obs_, _ in open_frames[:6]:
        d = np.ascontiguousarray(obs_.depth.numpy()[40:200, 60:300], dtype=np.float32)
        cases.append((cv2.resize(d, (120, 80), interpolation=cv2.INTER_AREA),
                      cv2.resize((d > 0).astype(np.float32), (120, 80), interpolation=cv2.INTER_AREA)))
    frac = rng.choice([0.0, 0.25, 0.5, 0.75, 1.0], (50, 70)).astype(np.float32)
    cases.append(((rng.random((50, 70)) * 400 * frac).astype(np.float32), frac))
    for total, frac in cases:
        consts = (np.float32(-40.5 + rng.normal()), np.float32(-30.25), np.float32(120.7), np.float32(120.3))
        got, want = block_depth(total, frac, *consts), numpy_form(total, frac, *(float(c) for c in consts))
        for a, b in zip(got, want):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
            assert np.array_equal(np.signbit(a), np.signbit(b))
        assert got[0].any() and not got[0].all()


def test_z_tip_choice_is_the_loop_it_replaced():
    """``separated`` (numba) keeps the candidates the detector's loop keeps (each farther than the
    separation from every one kept before, ``np.linalg.norm`` in float32, up to the limit) on random
    clouds at every density, and reports the ties it cannot decide in float64: a pair exactly at the
    separation is flagged, and the loop's answer is then the detector's."""
    from torchhand.detect._geodesic_kernel import separated

    def loop(pts, sep, limit):
        kept = []
        for i in range(len(pts)):
            if len(kept) >= limit:
                break
            if not any(np.linalg.norm(pts[i] - pts[j]) < sep for j in kept):
                kept.append(i)
        return kept

    rng = np.random.default_rng(8)
    sizes = set()
    for _ in range(400):
        m = int(rng.integers(0, 40))
        pts = (rng.normal(0, rng.choice([3.0, 15.0, 60.0]), (m, 3)) + [0, 0, 400]).astype(np.float32)
        sep, limit = float(rng.choice([5.0, 12.0, 30.0])), int(rng.integers(1, 8))
        got, ambiguous = separated(pts, sep, limit)
        assert not ambiguous and got.tolist() == loop(pts, sep, limit)
        sizes.add(len(got))
    assert {0, 1} < sizes and max(sizes) >= 5
    pts = np.array([[0, 0, 400], [10, 0, 400], [3, 4, 400]], np.float32)  # the third is 5 mm from the first
    assert separated(pts, 5.0, 5)[1] and not separated(pts, 4.0, 5)[1]
    assert separated(pts, 4.0, 5)[0].tolist() == loop(pts, 4.0, 5) == [0, 1, 2]


def test_z_detector_fallback_gives_the_same_fingers(model, cfg, monkeypatch):
    """The Z detector's float32 loop, used when the compiled choice reports a tie, finds the same fingers
    (a pointing finger among curled ones, and an open hand with fingers in the image plane)."""
    import torchhand.detect.fingers as F

    frames = [observe(render(model, th)[0], CAM) for th in (pointing(model), open_hands(model, 1, 2)[0])]
    want = [[(f.kind, f.tip.tolist(), f.direction.tolist()) for f in detect_fingers(o, cfg)] for o in frames]
    monkeypatch.setattr(F, "_separated", lambda *a: (np.zeros(0, np.int64), True))
    got = [[(f.kind, f.tip.tolist(), f.direction.tolist()) for f in detect_fingers(o, cfg)] for o in frames]
    assert got == want and any(k == "z" for k, _, _ in want[0])


def test_compiled_palm_split_is_the_array_form_it_replaced(open_frames, cfg):
    """``split_hand`` (numba) against the numpy form it replaced: every finger's pixels, the palm points
    and the palm mask equal, on the open-hand frames with their detected fingers."""
    from torchhand.detect._geodesic_kernel import split_hand

    for obs, _ in open_frames[:10]:
        det = detect_fingers(obs, cfg)
        depth = obs.depth.numpy()
        grid = _downsample(depth, obs.camera, obs.crop, block_size(obs, cfg))
        label = np.zeros(grid.mask.shape, np.int8)  # segments from the fingers' own pixels
        for i, f in enumerate(det):
            label[(f.pixels[:, 1] - grid.full_origin[1]) // grid.k, (f.pixels[:, 0] - grid.full_origin[0]) // grid.k] = i + 1
        fu, fv = grid.full_origin
        hv, hu = np.nonzero(grid.full_mask)
        hl = label[hv // grid.k, hu // grid.k]
        cam = obs.camera
        pix, starts, points, palm = split_hand(grid.full_mask, label, grid.k, fu, fv, depth, len(det), cam.cx,
                                               cam.cy, cam.fx, cam.fy)
        for i in range(len(det)):
            sel = hl == i + 1
            want = np.stack([hu[sel] + fu, hv[sel] + fv], axis=1).astype(np.int64)
            assert np.array_equal(pix[starts[i]:starts[i + 1]], want) and len(want) > 0
        sel = hl == 0
        uu, vv = hu[sel] + fu, hv[sel] + fv
        zz = depth[vv, uu].astype(np.float64)
        want = np.stack([(uu - cam.cx) * zz / cam.fx, (vv - cam.cy) * zz / cam.fy, zz], axis=1)
        assert np.array_equal(points, want) and np.array_equal(palm, det.palm_mask)
        assert np.array_equal(det.palm_points, want)


def test_densest_sector_fraction():
    ang = np.radians(np.array([10.0, 20.0, 30.0, 40.0, 200.0]))
    assert _densest_sector_fraction(np.cos(ang), np.sin(ang)) == pytest.approx(0.8)
    ring = np.radians(np.arange(5.0, 360.0, 10.0))  # one point per 10-degree bin
    assert _densest_sector_fraction(np.cos(ring), np.sin(ring)) == pytest.approx(6 / 36)
    # the sector may wrap round +-180 degrees
    wrap = np.radians(np.array([170.0, 175.0, -175.0, -170.0]))
    assert _densest_sector_fraction(np.cos(wrap), np.sin(wrap)) == 1.0
    assert _densest_sector_fraction(np.zeros(0), np.zeros(0)) == 1.0


def test_straight_finger_kinematics_matches_the_model(model):
    kin = StraightFingerKinematics(model)
    g = torch.Generator().manual_seed(0)
    q = torch.rand(16, 16, generator=g, dtype=torch.float64) - 0.5
    q[:, :3] = q[:, :3] * 200 + torch.tensor([0.0, 0.0, 400.0], dtype=torch.float64)
    q[:, 3:6] *= 4
    theta = torch.zeros(16, 26, dtype=torch.float64)
    theta[:, _FREE] = q
    joints = HandModel(scale=model.scale).double().joints(theta)
    tips, dirs, normal = kin(q)
    assert torch.allclose(tips, joints[:, list(TIP_JOINTS)], atol=1e-3)
    axis = joints[:, list(TIP_JOINTS)] - joints[:, [1, 5, 9, 13, 17]]
    assert torch.allclose(dirs, axis / axis.norm(dim=-1, keepdim=True), atol=1e-6)
    assert torch.allclose(normal.norm(dim=-1), torch.ones(16, dtype=torch.float64))
    # the palm faces the camera at theta = 0
    assert kin(torch.zeros(1, 16, dtype=torch.float64))[2][0, 2] < -0.99


def test_enumeration_holds_the_true_assignment(model):
    cycle = _kinematics(model).cycle
    assert cycle == [3, 2, 1, 0, 4]  # little, ring, middle, index, thumb: image angle order round the palm
    joints = model.joints(model.rest_pose((0.0, 0.0, 400.0))[None])[0].double().numpy()
    centre = joints[[0, 1, 5, 9, 13]].mean(0)
    counts = {}
    for f in range(1, 6):
        for fingers in ([0, 1, 2, 3, 4][:f], [4, 0, 2, 3, 1][:f]):
            tips = joints[[TIP_JOINTS[i] for i in fingers]]
            hyps = enumerate_assignments(tips, centre, cycle)
            assert (tuple(fingers), "palm") in hyps
            counts[f] = len(hyps)
    # C(5, f) ordered subsets x f cyclic shifts x 2 sides
    assert counts == {1: 10, 2: 40, 3: 60, 4: 40, 5: 10}


# --- detection ------------------------------------------------------------------------------------------
def test_open_hands_recall_and_precision(open_frames, cfg):
    """Measured on these 24 frames: recall 0.90, precision 1.00, tip error median 1.7 mm (mean 3.0).
    The misses: thumbs lying over the palm in the image (thumb recall 0.71) and ring fingers that
    observe() cut off where two spheres of the model barely touch (ring recall 0.79; the four fingers are
    found in every frame where the mask has them)."""
    tp = fp = 0
    per_finger = np.zeros(5)
    errors = []
    for obs, joints in open_frames:
        det = detect_fingers(obs, cfg)
        a, b, hit = match(det, joints)
        tp, fp = tp + a, fp + b
        for i in hit:
            per_finger[i] += 1
        tips = joints[list(TIP_JOINTS)].numpy()
        errors += [np.linalg.norm(tips - f.tip, axis=1).min() for f in det]
        assert all(f.kind == "xy" for f in det)
        for f in det:  # output contract
            assert f.tip.shape == (3,) and f.direction.shape == (3,)
            assert abs(np.linalg.norm(f.direction) - 1) < 1e-6 and 0 <= f.confidence <= 1
            assert f.pixels.ndim == 2 and f.pixels.shape[1] == 2
            assert bool(obs.mask[torch.as_tensor(f.pixels[:, 1]), torch.as_tensor(f.pixels[:, 0])].all())
        assert det.palm_mask.sum() == obs.mask.numpy().sum() - sum(len(f.pixels) for f in det)
    n = len(open_frames)
    recall, precision = tp / (5 * n), tp / max(tp + fp, 1)
    assert recall > 0.85
    assert precision > 0.95
    assert per_finger[:4].min() / n > 0.7  # the four fingers
    assert per_finger[4] / n > 0.5  # the thumb
    assert np.median(errors) < 5.0


def test_two_curled_fingers_leave_three(model, cfg):
    """Measured on these 20 frames: 3 detections in 16, 2 in 4 (a thumb over the palm), no wrong one."""
    counts, wrong = [], 0
    for k, pair in enumerate([(1, 2), (2, 3), (0, 1), (0, 3), (1, 3)]):
        for th in curl(open_hands(model, 4, seed=40 + k), pair):
            d, joints = render(model, th)
            obs_ = observe(d, CAM)
            det = detect_fingers(obs_, cfg)
            _, fp, hit = match(det, joints)
            counts.append(len(det))
            wrong += fp + len(hit & set(pair))
    counts = np.array(counts)
    assert np.mean(counts == 3) >= 0.7
    assert counts.min() >= 2 and counts.max() <= 4
    assert wrong <= 3


@pytest.mark.parametrize("tilt,depth", [(0.0, 320.0), (0.1, 350.0), (0.2, 380.0), (0.0, 450.0)])
def test_finger_pointing_at_the_camera_is_a_z_finger(model, cfg, tilt, depth):
    """Index pointing at the camera out of a fist (tilted by up to 0.2 rad).  Measured on 20 such frames
    (320-450 mm, tilt 0-0.3 rad): Z finger found in 17, the other 3 (tilt 0.3) as an XY finger; no
    detection on the fist's curled fingers."""
    d, joints = render(model, pointing(model, depth=depth, tilt=tilt))
    det = detect_fingers(observe(d, CAM), cfg)
    z = [f for f in det if f.kind == "z"]
    assert len(z) == 1
    assert np.linalg.norm(z[0].tip - joints[4].numpy()) < TIP_MM
    assert z[0].direction[2] < -0.7  # towards the camera
    assert len(det) == 1


def test_z_finger_next_to_xy_fingers(model, cfg):
    d, joints = render(model, pointing(model, depth=380.0, others_curled=False))
    det = detect_fingers(observe(d, CAM), cfg)
    kinds = [f.kind for f in det]
    assert kinds.count("z") == 1 and kinds.count("xy") >= 3
    assert kinds.index("z") == len(kinds) - 1  # XY fingers come first
    z = det[kinds.index("z")]
    assert np.linalg.norm(z.tip - joints[4].numpy()) < TIP_MM
    tp, fp, _ = match(det, joints)
    assert fp == 0


def test_empty_observation(model, cfg):
    obs_ = observe(np.zeros((240, 320), np.float32), CAM)
    det = detect_fingers(obs_, cfg)
    assert len(det) == 0 and list(det) == []
    assert init_from_fingers(model, obs_, det) is None
    assert init_from_fingers(model, obs_, []) is None


# --- initialization -------------------------------------------------------------------------------------
def test_init_from_fingers_on_open_hands(model, open_frames, cfg):
    """Measured on these 24 frames: 6-joint error median 2.4 mm, 2.1 mm mean over the 14 frames with all
    five fingers detected; mean 10.9 mm, which the frames with an undetected (hence curled) finger
    dominate (18-35 mm each: the curled finger's tip is ~100 mm off).  The winning assignment is the
    true one in 22 frames; in the other 2 the ring finger is missing and the middle finger fits the ring
    finger's place better (straight fingers with free abduction cannot tell them apart)."""
    errors, errors_true, full = [], [], []
    agree = 0
    for obs_, joints in open_frames:
        det = detect_fingers(obs_, cfg)
        theta, cost = init_from_fingers(model, obs_, det)
        assert theta.shape == (26,) and np.isfinite(cost)
        assert torch.equal(theta, model.clamp(theta))
        e = float(joint_error(model.joints(theta[None]), joints[None]))
        tips = joints[list(TIP_JOINTS)].numpy()
        true = tuple(int(np.linalg.norm(tips - f.tip, axis=1).argmin()) for f in det)
        h = init_hypotheses(model, obs_, det)
        agree += h.assignments[0] == true
        theta_t, cost_t = init_from_fingers(model, obs_, det, assignments=[true])
        et = float(joint_error(model.joints(theta_t[None]), joints[None]))
        errors.append(e)
        errors_true.append(et)
        if len(det) == 5:
            full.append(e)
        # the enumeration holds the true assignment (solved there from one start, here from two)
        assert cost <= 1.02 * cost_t + 0.1
    errors, errors_true = np.array(errors), np.array(errors_true)
    assert np.median(errors) < 5.0
    assert np.mean(errors) < 15.0
    assert np.mean(full) < 5.0 and len(full) >= 12
    assert agree / len(open_frames) >= 0.8
    assert np.median(np.abs(errors - errors_true)) < 0.5


def test_init_with_a_single_finger_stays_sane(model):
    """One detected finger leaves the problem underdetermined: the prior keeps it well-posed."""
    d, joints = render(model, pointing(model, depth=380.0, tilt=0.2))
    obs_ = observe(d, CAM)
    det = [f for f in detect_fingers(obs_, FingerConfig.from_model(model)) if f.kind == "z"]
    assert len(det) == 1
    h = init_hypotheses(model, obs_, det, InitConfig(max_solved=None))  # a plain list: the palm comes from obs
    assert len(h.costs) == 10 and torch.isfinite(h.thetas).all()
    # the index (finger 0) ends where the detection says, whichever identity won
    best = model.joints(h.thetas[:1])[0]
    won = h.assignments[0][0]
    assert torch.norm(best[TIP_JOINTS[won]] - torch.as_tensor(det[0].tip, dtype=torch.float32)) < 10.0


def test_undetected_fingers_can_take_the_last_pose(model, open_frames, cfg):
    """``last=`` replaces only the curl: the same solve (costs, identities, the global pose and the
    detected fingers), the undetected fingers at the given pose's angles.  Given the frame's own pose (a
    tracker whose last pose is right), the frames with a missed finger are no longer dominated by it:
    measured on these 24 frames, 9 with a missed finger, 6-joint error mean 19.4 -> 4.4 mm there."""
    partial_curl, partial_last = [], []
    for (obs_, joints), theta in zip(open_frames, open_hands(model, 24, seed=11)):
        det = detect_fingers(obs_, cfg)
        h0 = init_hypotheses(model, obs_, det)
        h1 = init_hypotheses(model, obs_, det, last=theta)
        assert h0.assignments == h1.assignments and torch.equal(h0.costs, h1.costs)
        found = set(h1.assignments[0])
        for i, f in enumerate(FINGERS):
            sl = finger_slice(f)
            want = h0.thetas[0, sl] if i in found else model.clamp(theta)[sl]
            assert torch.allclose(h1.thetas[0, sl], want, atol=1e-6)
        assert torch.equal(h1.thetas[:, :6], h0.thetas[:, :6])
        if len(found) < 5:
            err = lambda h: float(joint_error(model.joints(h.thetas[:1]), joints[None]))
            partial_curl.append(err(h0))
            partial_last.append(err(h1))
    assert len(partial_curl) >= 5
    assert np.mean(partial_last) < 0.5 * np.mean(partial_curl)


def test_solving_the_best_starts_keeps_the_winner(model, open_frames, cfg):
    """max_solved: only the hypotheses of lowest Eq. 5 cost at the rigid start are refined.  Measured on
    these 24 frames: the same winner as solving all of them in all 24 (each hypothesis is solved on its
    own, so the same winner has the same cost); on the subject-1 motion, harder, in 82%."""
    agree = 0
    for obs_, _ in open_frames:
        det = detect_fingers(obs_, cfg)
        every = init_hypotheses(model, obs_, det, InitConfig(max_solved=None))
        best = init_hypotheses(model, obs_, det, InitConfig(max_solved=8))
        assert len(best.costs) == min(8, len(every.costs))
        assert float(best.costs[0]) >= float(every.costs[0]) - 1e-3  # a subset cannot do better
        if best.assignments[0] == every.assignments[0]:
            agree += 1
            assert abs(float(best.costs[0]) - float(every.costs[0])) < 1e-3
    assert agree >= 0.9 * len(open_frames)


def test_init_rejects_bad_settings(model, open_frames, cfg):
    obs_, _ = open_frames[0]
    det = detect_fingers(obs_, cfg)
    with pytest.raises(ValueError, match="26 numbers"):
        init_hypotheses(model, obs_, det, last=torch.zeros(25))
    with pytest.raises(ValueError, match="max_solved"):
        InitConfig(max_solved=0)
    with pytest.raises(ValueError, match="backend"):
        InitConfig(backend="cuda")


def _random_problems(model, B, seed):
    """B random Eq. 5 problems: targets from straight-finger poses, 1-5 detected fingers each, and a start
    perturbed from the true pose (rotation up to ~0.3 rad, 20 mm, finger angles anywhere in range)."""
    from torchhand.detect.init_pose import _exp_so3, _Problem

    kin = _kinematics(model)
    rng = np.random.default_rng(seed)
    lo, hi = kin.free_limits
    R = _exp_so3(rng.normal(0, 0.5, (B, 3)))
    t = rng.normal(0, 30, (B, 3)) + [0, 0, 350]
    ang = rng.uniform(lo, hi, (B, 10))
    tips, dirs, _, _ = kin.forward(R, t, ang)
    active = np.zeros((B, 5), bool)
    for b in range(B):
        active[b, rng.choice(5, rng.integers(1, 6), replace=False)] = True
    t_obs = np.where(active[..., None], tips + rng.normal(0, 2, tips.shape), 0.0)
    d_obs = np.where(active[..., None], dirs, 0.0)
    n_obs = kin.forward(R[:1], t[:1], ang[:1])[2][0]
    prob = _Problem(kin, t_obs, d_obs, active, n_obs, InitConfig())
    start = (_exp_so3(rng.normal(0, 0.15, (B, 3))) @ R, t + rng.normal(0, 10, (B, 3)), rng.uniform(lo, hi, (B, 10)))
    return kin, prob, start


def test_compiled_solver_matches_the_numpy_reference(model, open_frames, cfg):
    """The numba solver (the default) and the numpy one are the same maths in a different order of float64
    operations: on 200 random problems (1-5 fingers, starts off the truth) the refined poses and costs
    agree to 1e-7 (measured: at most 4e-12; the poses are mm and rad, 4 LM iterations of 16-unknown systems
    whose active part is well conditioned), and the ranking of the starts to 1e-9.  End to end, on the
    24 open-hand frames, every hypothesis, the float32 outputs are equal (measured: bitwise)."""
    from torchhand.detect.init_pose import _levenberg_marquardt

    kin, prob, (R, t, ang) = _random_problems(model, 200, seed=3)
    lo, hi = kin.free_limits
    out = {}
    for backend in ("numpy", "numba"):
        prob.backend = backend
        out[backend] = _levenberg_marquardt(prob, R.copy(), t.copy(), ang.copy(), lo, hi, InitConfig())
        out[backend + " costs"] = prob.costs(R, t, ang)
    for a, b in zip(out["numpy"], out["numba"]):
        assert np.abs(a - b).max() < 1e-7
    assert np.abs(out["numpy costs"] - out["numba costs"]).max() < 1e-9
    # the start: palm frame (3,000 points) and the rigid fits (Kabsch there, Horn's quaternion here)
    from torchhand.detect import _init_kernel as K
    from torchhand.detect.init_pose import _exp_so3, _kabsch, _palm_frame

    rng = np.random.default_rng(4)
    pts = (rng.normal(0, 1, (3000, 3)) * [40, 30, 4]) @ _exp_so3(rng.normal(0, 0.4, (1, 3)))[0].T + [0, 0, 350]
    for a, b in zip(_palm_frame(pts), K.palm_frame(pts)):
        assert np.abs(a - b).max() < 1e-9
    src = rng.normal(0, 40, (60, 12, 3))
    dst = src @ _exp_so3(rng.normal(0, 1.0, (60, 3))).swapaxes(1, 2) + rng.normal(0, 50, (60, 1, 3))
    dst = dst + rng.normal(0, 3, dst.shape)
    R_np = _kabsch(src, dst)
    R_nb, t_nb = K.rigid_fit(src, dst)
    assert np.abs(R_np - R_nb).max() < 1e-9
    assert np.abs((dst - src @ R_np.swapaxes(1, 2)).mean(1) - t_nb).max() < 1e-7
    # the solve did something: the costs fell from the starts'
    assert np.median(out["numba"][3]) < 0.5 * np.median(out["numba costs"])
    for obs_, _ in open_frames:
        det = detect_fingers(obs_, cfg)
        h = {be: init_hypotheses(model, obs_, det, InitConfig(max_solved=None, backend=be)) for be in ("numpy", "numba")}
        assert h["numpy"].assignments == h["numba"].assignments
        assert torch.allclose(h["numpy"].thetas, h["numba"].thetas, atol=1e-5)
        assert torch.allclose(h["numpy"].costs, h["numba"].costs, atol=1e-4)


def test_compiled_starts_and_pose_assembly_are_the_array_forms(model, open_frames, cfg):
    """The initialization's set-up and its last step, compiled (``starts``, ``full_theta``) and sliced
    (``_Problem.subset``), against the numpy forms they replaced, bitwise: the targets and rigid starts of
    every hypothesis of the open-hand frames, the pose assembly of random solutions (angles beyond the
    limits, any fingers undetected, with and without a last pose), and a problem's subset against the
    problem built from the subset's rows.  Then end to end with the default 8 solved starts: the numba
    and numpy backends pick the same assignments, poses within 1e-5."""
    from torchhand.detect import _init_kernel as K
    from torchhand.detect.init_pose import _full_theta, _palm_frame, _Problem, _rigid_targets

    kin = _kinematics(model)
    checked = 0
    for obs_, _ in open_frames[:12]:
        det = detect_fingers(obs_, cfg)
        if not len(det):
            continue
        tips = np.stack([f.tip for f in det]).astype(np.float64)
        dirs = np.stack([f.direction for f in det]).astype(np.float64)
        centre, n_obs = _palm_frame(det.palm_points.astype(np.float64))
        hyps = enumerate_assignments(tips, centre, kin.cycle)
        A = np.array([h[0] for h in hyps], dtype=np.int64)
        back = np.array([h[1] == "back" for h in hyps])
        t_obs, d_obs, active, R, t = K.starts(A, back, tips, dirs, centre, n_obs, kin.rest_tips, kin.rest_dirs,
                                              kin.palm_centre, kin.palm_radius, kin.normal, kin.scale, 40.0)
        rows = np.arange(len(A))[:, None]
        want = np.zeros((len(A), 5, 3)), np.zeros((len(A), 5, 3)), np.zeros((len(A), 5), bool)
        want[0][rows, A], want[1][rows, A], want[2][rows, A] = tips, dirs, True
        for a, b in zip((t_obs, d_obs, active), want):
            assert np.array_equal(a, b)
        src, dst = _rigid_targets(kin, A, back, tips, dirs, centre, n_obs, 40.0)  # the numpy form's pairs
        R_ref, t_ref = K.rigid_fit(src, np.ascontiguousarray(dst))
        assert np.array_equal(R, R_ref) and np.array_equal(t, t_ref)
        prob = _Problem(kin, t_obs, d_obs, active, n_obs, InitConfig())
        keep = np.argsort(prob.costs(R, t, np.zeros((len(A), 10))), kind="stable")[:8]
        sub, fresh = prob.subset(keep), _Problem(kin, t_obs[keep], d_obs[keep], active[keep], n_obs, InitConfig())
        for name, value in vars(fresh).items():
            if isinstance(value, np.ndarray):
                assert np.array_equal(getattr(sub, name), value), name
        checked += 1
    assert checked >= 10
    rng = np.random.default_rng(5)
    lo, hi = kin.limits
    for last in (None, torch.as_tensor(rng.uniform(lo, hi)).float()):
        q = np.concatenate([rng.normal(0, 100, (40, 3)) + [0, 0, 350], rng.uniform(-3.5, 3.5, (40, 3)),
                            rng.uniform(-1.5, 2.5, (40, 10))], 1)  # angles beyond the limits too
        active = rng.random((40, 5)) < 0.5
        got = _full_theta(kin, q, active, InitConfig(), last)
        assert np.array_equal(got, _full_theta(kin, q, active, InitConfig(backend="numpy"), last))
        assert (got >= lo).all() and (got <= hi).all() and (got == lo).any() and (got == hi).any()
    for obs_, _ in open_frames[:8]:
        det = detect_fingers(obs_, cfg)
        h = {be: init_hypotheses(model, obs_, det, InitConfig(backend=be)) for be in ("numpy", "numba")}
        assert h["numpy"].assignments == h["numba"].assignments and len(h["numba"].assignments) <= 8
        assert torch.allclose(h["numpy"].thetas, h["numba"].thetas, atol=1e-5)
