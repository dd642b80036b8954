"""Tests of app.analysis (projection, qimage): the paper's Section III picture (PCA / kernel PCA plane, Q images,
policy, markers)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from scipy.ndimage import map_coordinates
from sklearn.decomposition import PCA, KernelPCA

from app.analysis.projection import (
    PREIMAGE_FLOOR,
    TARGET_A,
    TARGET_B,
    ExpandingExtent,
    Marker,
    ProjectionTracker,
    anchor_sizes,
    axis_ticks,
    failure_markers,
)
from app.analysis.qimage import contour_lines, gaussian_q_image, grid_points, policy_image, q_image, q_image_preimage
from app.analysis.separability import separability
from decoder import QKTD

D = 14


def two_class_states(n: int, *, seed: int, d: int = D) -> tuple[np.ndarray, np.ndarray]:
    """n firing-rate-like states of two targets (A, B), each a noisy class mean."""
    rng = np.random.default_rng(seed)
    means = rng.uniform(5.0, 20.0, size=(2, d))
    targets = rng.integers(0, 2, size=n)
    states = np.maximum(means[targets] + rng.normal(0.0, 3.0, size=(n, d)), 0.0)
    return states, targets


def run_closed_loop(states: np.ndarray, targets: np.ndarray, tracker: ProjectionTracker | None = None):
    """Trials of the single-step task with the real decoder (action 0 = left = A, 1 = right = B)."""
    dec = QKTD(n_actions=2, step_size=0.5, discount=1.0, trace_decay=0.0, kernel_size="adaptive", seed=0)
    frames = []
    for t, (x, target) in enumerate(zip(states, targets, strict=True)):
        action = dec.act(x)
        reward = 1.0 if action == target else -1.0
        dec.update(x, action, reward)
        if tracker is not None:
            frames.append(tracker.step(x, target=int(target), success=reward > 0, decoder=dec, trial=t))
    return dec, frames


def direct_q(dec: QKTD, preimages: np.ndarray, coefs: np.ndarray | None = None) -> np.ndarray:
    """Q at preimages by the definition, (points x centres x d) differences, no norm expansion."""
    centers, h = dec.centers, dec.kernel_size_
    coefs = dec.coefficients if coefs is None else coefs
    out = np.empty((preimages.shape[0], dec.n_actions))
    for start in range(0, preimages.shape[0], 512):
        diff = preimages[start : start + 512, None, :] - centers[None, :, :]
        out[start : start + 512] = np.exp(-np.sum(diff * diff, axis=2) / (2.0 * h * h)) @ coefs
    return out


def assert_close_relative(actual: np.ndarray, expected: np.ndarray, rtol: float = 1e-9) -> None:
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=rtol * float(np.abs(expected).max()))


@pytest.fixture(scope="module")
def trained():
    states, targets = two_class_states(40, seed=1)
    tracker = ProjectionTracker("pca", preimage="plain", grid_size=(48, 40))
    dec, frames = run_closed_loop(states, targets, tracker)
    return states, targets, dec, frames


# ------------------------------------------------------------------ Q images
def test_pca_q_images_equal_decoder_q_values_at_preimages(trained):
    states, _, dec, frames = trained
    frame = frames[-1]
    assert frame.ready and frame.q_images.shape == (2, 40, 48) and frame.policy.shape == (40, 48)
    np.testing.assert_allclose(frame.mean, states.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(frame.basis.T @ frame.basis, np.eye(2), atol=1e-12)
    # Pre-images by hand: x_hat = mean + W y for each node, image [row = y, col = x].
    i, j = 7, 31
    x_hat = frame.mean + frame.basis @ np.array([frame.xs[j], frame.ys[i]])
    assert_close_relative(frame.q_images[:, i, j], dec.q_values(x_hat[None, :])[0])
    preimages = frame.mean + grid_points(frame.xs, frame.ys) @ frame.basis.T
    expected = dec.q_values(preimages).T.reshape(2, frame.ys.size, frame.xs.size)
    assert np.abs(expected).max() > 0.1  # a trained decoder: the comparison is not between zeros
    assert_close_relative(frame.q_images, expected)
    assert_close_relative(q_image_preimage(dec, frame.mean, frame.basis, frame.xs, frame.ys), expected)
    assert_close_relative(q_image(dec, frame.mean, frame.basis, frame.xs, frame.ys), expected)  # read-only inputs


def test_fast_image_equals_direct_evaluation_for_any_plane(trained):
    _, _, dec, _ = trained
    rng = np.random.default_rng(2)
    basis, _ = np.linalg.qr(rng.normal(size=(D, 2)))
    mean = dec.centers.mean(axis=0) + rng.normal(0.0, 2.0, size=D)
    # A wide grid: far corners make most kernel values underflow to 0 (no inf * 0, no NaN).
    xs, ys = np.linspace(-60.0, 40.0, 37), np.linspace(-30.0, 90.0, 23)
    fast = q_image(dec, mean, basis, xs, ys)
    direct = direct_q(dec, mean + grid_points(xs, ys) @ basis.T).T.reshape(2, ys.size, xs.size)
    assert np.isfinite(fast).all() and np.abs(direct).max() > 0.1
    assert_close_relative(fast, direct)
    # The same from torch inputs, and in float32 to float32 accuracy.
    from_torch = gaussian_q_image(
        torch.from_numpy(dec.centers), torch.from_numpy(dec.coefficients), dec.kernel_size_, mean, basis, xs, ys
    )
    assert_close_relative(from_torch, direct)
    single = q_image(dec, mean, basis, xs, ys, dtype=torch.float32)
    np.testing.assert_allclose(single, direct, atol=1e-4 * np.abs(direct).max())
    # The decoder's coefficients are sparse (one action per centre, eq. (3)); dense ones take the stacked GEMM.
    assert np.all(np.count_nonzero(dec.coefficients, axis=1) <= 1)
    dense = dec.coefficients + np.linspace(-0.3, 0.2, dec.n_centers)[:, None]
    stacked = gaussian_q_image(dec.centers, dense, dec.kernel_size_, mean, basis, xs, ys)
    assert_close_relative(stacked, direct_q(dec, mean + grid_points(xs, ys) @ basis.T, dense).T.reshape(2, 23, 37))
    for split in (True, False):  # both contractions, forced, on both kinds of coefficients
        assert_close_relative(q_image(dec, mean, basis, xs, ys, split_actions=split), direct)
        forced = gaussian_q_image(dec.centers, dense, dec.kernel_size_, mean, basis, xs, ys, split_actions=split)
        assert_close_relative(forced, stacked)


def test_fast_image_in_blocks_of_centres(monkeypatch):
    import app.analysis.qimage

    states, targets = two_class_states(300, seed=8)
    dec, _ = run_closed_loop(states, targets)
    monkeypatch.setattr(app.analysis.qimage, "_CHUNK_ELEMENTS", 1)  # the smallest block, 256 centres: two blocks
    basis, _ = np.linalg.qr(np.random.default_rng(9).normal(size=(D, 2)))
    mean, xs, ys = states.mean(axis=0), np.linspace(-30.0, 30.0, 9), np.linspace(-20.0, 25.0, 6)
    direct = direct_q(dec, mean + grid_points(xs, ys) @ basis.T).T.reshape(2, 6, 9)
    assert_close_relative(q_image(dec, mean, basis, xs, ys), direct)
    dense = dec.coefficients + 0.05
    expected = direct_q(dec, mean + grid_points(xs, ys) @ basis.T, dense).T.reshape(2, 6, 9)
    assert_close_relative(gaussian_q_image(dec.centers, dense, dec.kernel_size_, mean, basis, xs, ys), expected)


def test_fast_image_prunes_only_exact_zeros(trained):
    _, _, dec, _ = trained
    frame_basis = np.eye(D)[:, :2]
    # Centres far from a small grid: their contributions are below the smallest subnormal, the image is 0.
    mean = dec.centers.mean(axis=0) + 1e4
    image = q_image(dec, mean, frame_basis, np.linspace(-1, 1, 5), np.linspace(-1, 1, 4))
    assert image.shape == (2, 4, 5) and np.all(image == 0.0)


def test_non_orthonormal_basis_is_refused(trained):
    _, _, dec, _ = trained
    with pytest.raises(ValueError, match="orthonormal"):
        q_image(dec, np.zeros(D), 2.0 * np.eye(D)[:, :2], np.linspace(0, 1, 3), np.linspace(0, 1, 3))


def test_kernel_pca_q_images_equal_decoder_at_its_preimages():
    states, targets = two_class_states(30, seed=3)
    tracker = ProjectionTracker("kernel_pca", preimage="plain", grid_size=24)
    dec, frames = run_closed_loop(states, targets, tracker)
    frame = frames[-1]
    assert frame.ready and frame.basis is None and frame.q_images.shape == (2, 24, 24)
    # An independent fit of the same kernel PCA (standardised states) gives the raw coordinates, up to each
    # axis's sign: the frame shows raw * signs, and its pre-images must undo the signs.
    mean = states.mean(axis=0)
    scale = np.sqrt(np.mean(np.sum((states - mean) ** 2, axis=1)))
    kpca = KernelPCA(2, kernel="rbf", gamma=0.5, fit_inverse_transform=True, alpha=1e-3, eigen_solver="dense")
    raw = kpca.fit_transform((states - mean) / scale)
    signs = np.sign(np.sum(raw * frame.projected_states, axis=0))
    np.testing.assert_allclose(frame.projected_states, raw * signs, atol=1e-9)
    nodes = grid_points(frame.xs, frame.ys)
    preimages = mean + scale * kpca.inverse_transform(nodes * signs)
    np.testing.assert_allclose(tracker.preimages(nodes), preimages, rtol=1e-9, atol=1e-9)
    expected = dec.q_values(preimages).T.reshape(2, 24, 24)
    assert np.abs(expected).max() > 0.1
    assert_close_relative(frame.q_images, expected)
    # Orientation kept between frames: the common states' coordinates never correlate clearly negatively, axis by
    # axis (a component that turned nearly orthogonal to its former self between two frames has no sign to keep).
    for before, after in itertools.pairwise(f for f in frames if f.ready):
        common = after.projected_states[: before.n_states]
        dots = np.sum(before.projected_states * common, axis=0)
        cosines = dots / (np.linalg.norm(before.projected_states, axis=0) * np.linalg.norm(common, axis=0))
        assert np.all(cosines > -0.1)


# ------------------------------------------------------------------ orientation and extent
def test_consecutive_bases_keep_their_orientation(trained):
    frames = [f for f in trained[3] if f.ready]
    assert len(frames) >= 30
    for before, after in itertools.pairwise(frames):
        assert np.all(np.diag(before.basis.T @ after.basis) > 0.0)


@pytest.mark.parametrize("projection", ["pca", "lda", "kernel_pca"])
def test_orientation_depends_on_the_states_only_not_on_which_frames_were_drawn(projection):
    states, targets = two_class_states(36, seed=11)
    dec = _trained_decoder(states, targets, 2)
    every, last_only = ProjectionTracker(projection, grid_size=8), ProjectionTracker(projection, grid_size=8)
    for x, target in zip(states, targets, strict=True):
        every.step(x, target=int(target), success=True, decoder=dec)
        last_only.observe(x, target=int(target), success=True)
    a, b = every.frame(dec), last_only.frame(dec)
    np.testing.assert_array_equal(a.projected_states, b.projected_states)
    assert a.axis_labels == b.axis_labels
    # The signs are chained through anchors at fixed numbers of states: a fit on the first n states alone gives
    # the same axes up to sign (never swapped).
    if projection == "pca":
        np.testing.assert_allclose(np.abs(a.basis.T @ PCA(2).fit(states).components_.T), np.eye(2), atol=1e-9)
    assert anchor_sizes(3, 100) == [*range(3, 33), 39, 47, 57, 69, 83, 100]


def rotating_line(n: int, *, seed: int) -> np.ndarray:
    """States along a direction turning from -30 to -60 degrees in the (e0, e1) plane, spread growing."""
    rng = np.random.default_rng(seed)
    angles = np.deg2rad(np.linspace(-30.0, -60.0, n))
    spread = np.linspace(1.0, 3.0, n) * rng.choice([-1.0, 1.0], size=n) * rng.uniform(0.5, 1.0, size=n)
    states = 0.05 * rng.normal(size=(n, D))
    states[:, 0] += spread * np.cos(angles)
    states[:, 1] += spread * np.sin(angles)
    states[:, 2] += 0.3 * rng.normal(size=n)  # a second component, so the plane is well defined
    return states


def test_sklearn_sign_flip_is_undone():
    states = rotating_line(60, seed=5)
    raw = [PCA(n_components=2, svd_solver="full").fit(states[:t]).components_.T for t in range(3, 61)]
    raw_dots = [float(a[:, 0] @ b[:, 0]) for a, b in itertools.pairwise(raw)]
    assert min(raw_dots) < -0.5  # the construction does make scikit-learn flip the first component's sign
    tracker = ProjectionTracker("pca", grid_size=8)
    dec = QKTD(n_actions=2)
    frames = [tracker.step(x, target=0, success=True, decoder=dec) for x in states][2:]
    for before, after in itertools.pairwise(frames):
        assert np.all(np.diag(before.basis.T @ after.basis) > 0.0)


def test_axis_names_follow_the_component_when_the_variances_cross():
    rng = np.random.default_rng(6)
    # First the variance lies mostly along e0, then new states spread more along e1: PC 1 changes direction.
    early = rng.normal(size=(20, D)) * np.r_[3.0, 2.0, np.full(D - 2, 0.1)]
    late = rng.normal(size=(40, D)) * np.r_[1.0, 6.0, np.full(D - 2, 0.1)]
    states = np.vstack([early, late])
    first = PCA(2).fit(states[:20]).components_[0]
    last = PCA(2).fit(states).components_[0]
    assert abs(first[0]) > 0.9 and abs(last[1]) > 0.9  # scikit-learn's order swapped
    dec = QKTD(n_actions=2)
    tracker = ProjectionTracker("pca", grid_size=8)
    for t, x in enumerate(states, start=1):
        frame = tracker.step(x, target=0, success=True, decoder=dec)
        if t == 20:
            assert abs(frame.basis[0, 0]) > 0.9  # x is PC 1 = e0 early
            early_labels = frame.axis_labels
    assert abs(frame.basis[1, 0]) > 0.9  # x is PC 1 = e1 late: the axis shows the first component, named so
    ratio = PCA(2).fit(states).explained_variance_ratio_
    assert frame.axis_labels == (f"PC 1 ({ratio[0]:.0%} var)", f"PC 2 ({ratio[1]:.0%} var)")
    np.testing.assert_allclose(frame.axis_shares, ratio, rtol=1e-9)
    np.testing.assert_allclose(np.var(frame.projected_states, axis=0) / np.var(states, axis=0).sum(), ratio)
    assert early_labels[0].startswith("PC 1 (") and early_labels != frame.axis_labels


def test_lda_axis_names_state_the_between_target_share():
    states, targets = eight_target_states(96, seed=2)
    tracker = ProjectionTracker("lda", grid_size=8)
    for x, target in zip(states, targets, strict=True):
        tracker.observe(x, target=int(target), success=True)
    frame = tracker.frame(QKTD(n_actions=8))
    centred = states - states.mean(axis=0)
    means = np.stack([centred[targets == k].mean(axis=0) for k in range(8)])
    counts = np.bincount(targets)
    shares = [np.sum(counts * (means @ frame.basis[:, k]) ** 2) / np.sum(counts[:, None] * means**2) for k in (0, 1)]
    np.testing.assert_allclose(frame.axis_shares, shares, rtol=1e-9)
    assert frame.axis_labels == tuple(f"LD {k + 1} ({s:.0%} between-target var)" for k, s in enumerate(shares))


def test_axis_ticks_are_nice_values_inside_the_range():
    assert axis_ticks(-0.37, 1.2)[1] == ("0.0", "0.5", "1.0")
    assert axis_ticks(-23.0, 47.0)[1] == ("-20", "0", "20", "40")
    assert axis_ticks(-1234.5, -1000.2)[1] == ("-1200", "-1150", "-1100", "-1050")
    for low, high in ((-0.37, 1.2), (0.0, 0.01), (-3e4, 2.5e4), (17.2, 17.9)):
        values, labels = axis_ticks(low, high)
        assert 2 <= values.size <= 7 and np.all((values >= low) & (values <= high))
        steps = np.diff(values)
        np.testing.assert_allclose(steps, steps[0])
        mantissa = steps[0] / 10.0 ** np.floor(np.log10(steps[0]))
        assert any(np.isclose(mantissa, m) for m in (1.0, 2.0, 2.5, 5.0))
        np.testing.assert_allclose([float(label) for label in labels], values, atol=1e-9 * (high - low))
        assert len(set(labels)) == len(labels)
    frame_ticks = ProjectionTracker("pca", grid_size=8)
    for x in two_class_states(5, seed=1)[0]:
        frame_ticks.observe(x, target=0, success=True)
    frame = frame_ticks.frame(QKTD(n_actions=2))
    (_, xl), (_, yl) = frame.ticks()
    assert (xl, yl) == (axis_ticks(*frame.extent[:2])[1], axis_ticks(*frame.extent[2:])[1])


def test_extent_only_expands_and_covers_the_states(trained):
    frames = [f for f in trained[3] if f.ready]
    margin = 0.15
    previous = None
    for frame in frames:
        x0, x1, y0, y1 = frame.extent
        assert (frame.xs[0], frame.xs[-1], frame.ys[0], frame.ys[-1]) == frame.extent
        assert np.all(np.diff(frame.xs) > 0) and np.all(np.diff(frame.ys) > 0)
        pts = frame.projected_states
        low, high = pts.min(axis=0), pts.max(axis=0)
        pad = margin * np.max(high - low)
        box = (low[0] - pad, high[0] + pad, low[1] - pad, high[1] + pad)
        if previous is None:
            np.testing.assert_allclose(frame.extent, box)
        else:
            assert x0 <= previous[0] and x1 >= previous[1] and y0 <= previous[2] and y1 >= previous[3]
            union = (
                min(previous[0], box[0]),
                max(previous[1], box[1]),
                min(previous[2], box[2]),
                max(previous[3], box[3]),
            )
            np.testing.assert_allclose(frame.extent, union)
        previous = frame.extent
    # After the first states it settles: late frames move it by little.
    late = np.array([f.extent for f in frames[-10:]])
    assert np.all(np.ptp(late, axis=0) < 0.2 * (late[-1, 1] - late[-1, 0]))


def test_rank_one_cloud_gets_a_two_dimensional_grid():
    extent = ExpandingExtent(margin=0.1)
    x0, x1, y0, y1 = extent.update(np.array([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]))
    assert (x0, x1) == pytest.approx((-0.4, 4.4)) and (y0, y1) == pytest.approx((-0.4, 0.4))
    line = np.outer(np.arange(5.0), np.r_[1.0, 2.0, np.zeros(D - 2)])
    tracker = ProjectionTracker("pca", grid_size=16)
    dec, _ = run_closed_loop(line, np.array([0, 1, 0, 1, 0]))
    for x in line:
        frame = tracker.step(x, target=0, success=True, decoder=dec)
    assert frame.ready and np.isfinite(frame.q_images).all()
    assert frame.extent[3] > frame.extent[2] and frame.explained_variance_ratio[1] == pytest.approx(0.0, abs=1e-12)


# ------------------------------------------------------------------ policy, contours, markers
def test_policy_is_the_argmax_with_ties_to_the_lowest_index(trained):
    frame = trained[3][-1]
    np.testing.assert_array_equal(frame.policy, np.argmax(frame.q_images, axis=0))
    assert set(np.unique(frame.policy)) == {0, 1}  # both actions own part of the plane
    q = np.zeros((3, 2, 2))
    q[1, 0, 0] = q[2, 0, 0] = 1.0
    q[2, 1, 1] = 0.5
    np.testing.assert_array_equal(policy_image(q), [[1, 0], [0, 2]])


def test_contours_lie_at_their_levels(trained):
    frame = trained[3][-1]
    dx, dy = frame.xs[1] - frame.xs[0], frame.ys[1] - frame.ys[0]
    for action, lines in enumerate(frame.contours):
        image = frame.q_images[action]
        assert {line.level for line in lines} == set(np.linspace(image.min(), image.max(), 7)[1:-1])
        for line in lines:
            cols, rows = (line.points[:, 0] - frame.xs[0]) / dx, (line.points[:, 1] - frame.ys[0]) / dy
            values = map_coordinates(image, [rows, cols], order=1, mode="nearest")
            np.testing.assert_allclose(values, line.level, atol=1e-9 * np.ptp(image))
    # Explicit levels: those outside the image's range are skipped; a constant image has none.
    image = frame.q_images[0]
    lines = contour_lines(image, frame.xs, frame.ys, levels=[image.min() - 1.0, 0.0, image.max() + 1.0])
    assert lines and {line.level for line in lines} == {0.0}
    assert contour_lines(np.zeros((4, 4)), np.arange(4.0), np.arange(4.0)) == ()


def test_failure_markers_follow_the_paper():
    targets = np.array([TARGET_A, TARGET_A, TARGET_B, TARGET_B, 2])
    success = np.array([True, False, True, False, False])
    expected = [Marker.NONE, Marker.MISSED_A, Marker.NONE, Marker.MISSED_B, Marker.MISSED_OTHER]
    np.testing.assert_array_equal(failure_markers(targets, success), expected)


def test_frame_carries_each_states_target_and_outcome(trained):
    states, targets, _, frames = trained
    frame = frames[-1]
    np.testing.assert_array_equal(frame.targets, targets)
    np.testing.assert_array_equal(frame.markers, failure_markers(frame.targets, frame.success))
    np.testing.assert_allclose(frame.projected_states, (states - frame.mean) @ frame.basis, atol=1e-9)
    assert frame.trial == 39 and frame.n_states == 40 and frame.n_centers == 40
    assert not frame.success.all()  # the first trials fail: markers are exercised
    with pytest.raises(ValueError):
        frame.q_images[0, 0, 0] = 1.0  # frames are read-only


# ------------------------------------------------------------------ degenerate cases
@pytest.mark.parametrize("projection", ["pca", "kernel_pca", "lda"])
def test_too_few_states_and_zero_variance_are_not_ready(projection):
    dec = QKTD(n_actions=2)
    tracker = ProjectionTracker(projection, grid_size=8)
    x = np.full(D, 3.0)
    for t in range(2):
        frame = tracker.step(x, target=0, success=False, decoder=dec)
        assert not frame.ready and "not enough states" in frame.status and frame.n_states == t + 1
        assert frame.q_images.shape == (2, 0, 0) and frame.projected_states.shape == (0, 2)
    frame = tracker.step(x, target=1, success=True, decoder=dec)
    assert not frame.ready and "zero variance" in frame.status
    with pytest.raises(ValueError, match="no ready frame"):
        tracker.preimages([[0.0, 0.0]])


@pytest.mark.parametrize("projection", ["pca", "kernel_pca", "lda"])
def test_empty_and_single_centre_decoders_give_zero_images(projection):
    states, targets = two_class_states(6, seed=7)
    empty = QKTD(n_actions=2)
    single = QKTD(n_actions=2)
    single.update(states[0], 0, 1.0)
    assert single.n_centers == 1 and np.isnan(single.kernel_size_)
    for dec in (empty, single):
        tracker = ProjectionTracker(projection, grid_size=12)
        for x, target in zip(states, targets, strict=True):
            frame = tracker.step(x, target=int(target), success=False, decoder=dec)
        assert frame.ready and frame.q_images.shape == (2, 12, 12)
        assert np.all(frame.q_images == 0.0) and np.all(frame.policy == 0)
        assert frame.contours == ((), ())
        preimages = tracker.preimages(grid_points(frame.xs, frame.ys))
        np.testing.assert_array_equal(dec.q_values(preimages), 0.0)


def test_kernel_size_nan_or_no_centres_in_the_fast_image():
    mean, basis = np.zeros(3), np.eye(3)[:, :2]
    xs = ys = np.linspace(-1.0, 1.0, 5)
    centers, coefs = np.ones((2, 3)), np.array([[1.0, -1.0], [0.5, 0.0]])
    assert np.all(gaussian_q_image(centers, coefs, float("nan"), mean, basis, xs, ys) == 0.0)
    assert gaussian_q_image(np.empty((0, 3)), np.empty((0, 2)), 1.0, mean, basis, xs, ys).shape == (2, 5, 5)
    everywhere = gaussian_q_image(centers, coefs, float("inf"), mean, basis, xs, ys)
    np.testing.assert_array_equal(everywhere, np.broadcast_to([[[1.5]], [[-1.0]]], (2, 5, 5)))


# ------------------------------------------------------------------ the discriminant plane (LDA)
def eight_target_states(n: int, *, seed: int, d: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Cosine-tuned rates of 8 reach directions: a 2-D PCA folds them, LDA keeps them apart."""
    rng = np.random.default_rng(seed)
    angles = 2.0 * np.pi * np.arange(8) / 8
    preferred = rng.uniform(0.0, 2.0 * np.pi, size=d)
    depth = rng.uniform(1.0, 4.0, size=d)
    # A strong, target-independent common mode dominates the variance (as slow drift does in real recordings).
    common = rng.normal(size=d)
    targets = np.arange(n) % 8
    rates = 10.0 + depth * np.cos(angles[targets][:, None] - preferred[None, :])
    rates = rates + rng.normal(0.0, 8.0, size=(n, 1)) * common + rng.normal(0.0, 1.0, size=(n, d))
    return rates, targets


def _trained_decoder(states: np.ndarray, targets: np.ndarray, n_actions: int) -> QKTD:
    dec = QKTD(n_actions=n_actions, kernel_size="adaptive", seed=0)
    for x, target in zip(states, targets, strict=True):
        action = dec.act(x)
        dec.update(x, action, 1.0 if action == target else -1.0)
    return dec


@pytest.mark.parametrize(("n_targets", "states_of"), [(2, two_class_states), (8, eight_target_states)])
def test_lda_preimages_follow_the_pseudo_inverse_and_the_q_image_is_the_decoders(n_targets, states_of):
    states, targets = states_of(48, seed=3)
    dec = _trained_decoder(states, targets, n_targets)
    tracker = ProjectionTracker("lda", preimage="plain", grid_size=(9, 7))
    for x, target in zip(states, targets, strict=True):
        tracker.observe(x, target=int(target), success=True)
    frame = tracker.frame(dec, trial=48)
    assert frame.ready and frame.projection == "lda" and frame.q_images.shape == (n_targets, 7, 9)
    w = frame.basis
    # The projection y = W^T (x - mean); its pseudo-inverse maps a plane point back: x_hat = mean + pinv(W^T) y.
    np.testing.assert_allclose(frame.projected_states, (states - states.mean(axis=0)) @ w, atol=1e-9)
    points = grid_points(frame.xs, frame.ys)
    expected = states.mean(axis=0) + points @ np.linalg.pinv(w.T).T
    preimages = tracker.preimages(points)
    np.testing.assert_allclose(preimages, expected, atol=1e-9)
    np.testing.assert_allclose((preimages - frame.mean) @ w, points, atol=1e-9)  # they project back onto y
    # The Q image at the pre-images is the decoder's own q_values there (and the definition's).
    direct = dec.q_values(preimages).T.reshape(n_targets, 7, 9)
    np.testing.assert_allclose(frame.q_images, direct, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(frame.q_images, direct_q(dec, preimages).T.reshape(n_targets, 7, 9), atol=1e-10)


def test_lda_plane_separates_eight_directions_that_pca_folds():
    states, targets = eight_target_states(160, seed=1)
    dec = QKTD(n_actions=8)
    planes = {}
    for projection in ("pca", "lda"):
        tracker = ProjectionTracker(projection, grid_size=8)
        for x, target in zip(states, targets, strict=True):
            tracker.observe(x, target=int(target), success=True)
        planes[projection] = separability(tracker.frame(dec).projected_states, targets)
    assert planes["lda"] > 0.9 and planes["pca"] < planes["lda"] - 0.25


def test_lda_with_one_target_seen_falls_back_to_the_leading_component():
    states, _ = two_class_states(5, seed=2)
    tracker = ProjectionTracker("lda", grid_size=6)
    for x in states:
        tracker.observe(x, target=0, success=True)
    frame = tracker.frame(QKTD(n_actions=2))
    assert frame.ready
    np.testing.assert_allclose(frame.basis.T @ frame.basis, np.eye(2), atol=1e-12)
    pca = PCA(n_components=2).fit(states)
    np.testing.assert_allclose(np.abs(frame.basis.T @ pca.components_.T), np.eye(2), atol=1e-8)


def test_lda_with_no_more_states_than_targets_is_a_plane_not_an_error():
    # The first trials of an 8-target session: 3 states of 3 targets, then 8 of 8 (LDA needs more states than
    # classes); the plane is the leading components then, and LDA's once a target repeats.
    states, targets = eight_target_states(16, seed=4)
    order = np.argsort(targets, kind="stable")
    states, targets = states[order][::2], targets[order][::2]  # one state of each of the 8 targets first
    tracker = ProjectionTracker("lda", grid_size=6)
    dec = QKTD(n_actions=8)
    for t, (x, target) in enumerate(zip(states, targets, strict=True), start=1):
        tracker.observe(x, target=int(target), success=True)
        frame = tracker.frame(dec, trial=t)
        if t >= tracker.min_states:
            assert frame.ready, frame.status
            np.testing.assert_allclose(frame.basis.T @ frame.basis, np.eye(2), atol=1e-12)


# ------------------------------------------------------------------ the conditional picture and its agreement
def brute_force_agreement(tracker: ProjectionTracker, frame, dec: QKTD, states: np.ndarray) -> float:
    """Per state, by loops: the grid node nearest its plane coordinates, the policy there from the frame's Q at
    that node, and the decoder's greedy action at the state from the definition of Q (``direct_q``)."""
    nodes = grid_points(frame.xs, frame.ys)
    agree = 0
    for i, y in enumerate(frame.projected_states):
        node = int(np.argmin(np.sum((nodes - y) ** 2, axis=1)))
        row, col = divmod(node, frame.xs.size)
        region = int(np.argmax(frame.q_images[:, row, col]))
        greedy = int(np.argmax(direct_q(dec, states[i : i + 1])[0]))
        agree += region == greedy
    return agree / len(states)


def test_agreement_equals_a_brute_force_count():
    states, targets = eight_target_states(64, seed=5, d=20)
    dec = _trained_decoder(states, targets, 8)
    agreement = {}
    for preimage in ("plain", "conditional"):
        tracker = ProjectionTracker("pca", preimage=preimage, grid_size=(33, 29))
        for x, target in zip(states, targets, strict=True):
            tracker.observe(x, target=int(target), success=True)
        frame = tracker.frame(dec)
        assert frame.agreement == pytest.approx(brute_force_agreement(tracker, frame, dec, states), abs=1e-12)
        np.testing.assert_array_equal(frame.greedy_actions, np.argmax(direct_q(dec, states), axis=1))
        agreement[preimage] = frame.agreement
    # A PCA plane that folds 8 targets: the paper's pre-image misleads, the conditional Q less so.
    assert agreement["plain"] < 0.85 and agreement["conditional"] > agreement["plain"] + 0.05


def test_agreement_is_nan_while_not_ready():
    frame = ProjectionTracker("pca", grid_size=8).step(np.ones(D), target=0, success=True, decoder=QKTD(n_actions=2))
    assert not frame.ready and np.isnan(frame.agreement) and frame.greedy_actions.size == 0


@pytest.mark.parametrize("projection", ["pca", "kernel_pca"])  # LDA's plane need not be the states' plane
def test_conditional_equals_plain_when_the_states_lie_in_the_plane(projection):
    rng = np.random.default_rng(12)
    plane, _ = np.linalg.qr(rng.normal(size=(D, 2)))
    if projection == "kernel_pca":
        # Kernel PCA's learned pre-image is exact only on a 2-D manifold it reconstructs: the test's states are
        # then the pre-images of their own coordinates under a first fit.
        base = ProjectionTracker("kernel_pca", preimage="plain", grid_size=8)
        seeds = 5.0 + rng.normal(size=(30, 2)) @ plane.T * 3.0
        for x in seeds:
            base.observe(x, target=0, success=True)
        states = base.preimages(base.frame(QKTD(n_actions=2)).projected_states)
    else:
        states = 5.0 + rng.normal(size=(30, 2)) @ plane.T * 3.0
    targets = np.arange(30) % 2
    dec = _trained_decoder(states, targets, 2)
    frames = {}
    for preimage in ("plain", "conditional"):
        tracker = ProjectionTracker(projection, preimage=preimage, grid_size=(17, 13))
        for x, target in zip(states, targets, strict=True):
            tracker.observe(x, target=int(target), success=True)
        frames[preimage] = tracker.frame(dec)
    plain, conditional = frames["plain"], frames["conditional"]
    residual = np.abs(dec.q_values(states) - dec.q_values(tracker.preimages(conditional.projected_states))).max()
    if projection == "pca":
        assert residual < 1e-9
    np.testing.assert_allclose(conditional.q_images, plain.q_images, atol=10 * residual + 1e-9)
    assert np.all(np.isnan(plain.bandwidths)) and np.all(conditional.bandwidths > 0.0)


def test_conditional_q_by_the_formula_at_a_node():
    states, targets = eight_target_states(40, seed=6, d=16)
    dec = _trained_decoder(states, targets, 8)
    tracker = ProjectionTracker("lda", grid_size=(21, 19))
    for x, target in zip(states, targets, strict=True):
        tracker.observe(x, target=int(target), success=True)
    frame = tracker.frame(dec)
    y = frame.projected_states
    residuals = dec.q_values(states) - dec.q_values(frame.mean + y @ frame.basis.T)
    i, j = 11, 6
    node = np.array([frame.xs[j], frame.ys[i]])
    weights = [np.exp(-0.5 * np.sum(((node - y[k]) / frame.bandwidths[k]) ** 2)) for k in range(len(states))]
    correction = sum(w * r for w, r in zip(weights, residuals, strict=True)) / (sum(weights) + PREIMAGE_FLOOR)
    expected = dec.q_values((frame.mean + frame.basis @ node)[None, :])[0] + correction
    np.testing.assert_allclose(frame.q_images[:, i, j], expected, rtol=1e-9, atol=1e-12)
    # Each state's bandwidth is a third of its distance to the nearest other state (in units of the spread), within
    # Scott's cap and the half-cell floor.
    sigma = y.std(axis=0)
    scaled = y / sigma
    gaps = np.sort(np.sqrt(((scaled[:, None] - scaled[None]) ** 2).sum(-1)), axis=1)[:, 1]
    reach = np.minimum(gaps / 3.0, len(states) ** (-1 / 6))
    half_cell = 0.5 * np.array([frame.xs[1] - frame.xs[0], frame.ys[1] - frame.ys[0]])
    np.testing.assert_allclose(frame.bandwidths, np.maximum(reach[:, None] * sigma, half_cell), rtol=1e-12)


# ------------------------------------------------------------------ one orientation for the viewer and the report
@pytest.mark.parametrize("projection", ["pca", "lda"])
def test_the_reports_frame_and_the_recordings_frame_have_one_orientation(projection):
    from app.experiment.scenarios import get_scenario
    from app.runs.observers import FrameObserver
    from app.runs.pipeline import drive
    from app.runs.sources import ScenarioSource

    scenario = get_scenario("lapses").with_overrides(n_trials=40)  # seed 2: the case of issue 23
    recording = FrameObserver(projection, 16, keep=True)  # the recording's frames: every 6th trial and the last
    drive(ScenarioSource(scenario, 2).steps(6), [recording])
    for trial in (24, 40):  # a trial both drew, and the last
        report = FrameObserver(projection, 16, keep=True, due=lambda s, t=trial: s.record.trial == t, last_trial=trial)
        drive(ScenarioSource(scenario, 2).steps(), [report])
        assert list(report.frames) == [trial] and len(recording.frames) == 7
        ours, theirs = report.frames[trial], recording.frames[trial]
        np.testing.assert_array_equal(ours.basis, theirs.basis)
        np.testing.assert_array_equal(ours.projected_states, theirs.projected_states)
        assert ours.axis_labels == theirs.axis_labels
