"""Pose and point metrics: against evo, hand-computed cases, and invariances."""

import math
import sys

import numpy as np
import pytest
import torch

from avggt import metrics
from avggt.geometry import quaternion_to_matrix


def rot_z(deg):
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=torch.float64)


def pose(R, t):
    P = torch.eye(4, dtype=torch.float64)
    P[:3, :3], P[:3, 3] = R, torch.as_tensor(t, dtype=torch.float64)
    return P


def random_rotations(n, gen):
    return quaternion_to_matrix(torch.randn(n, 4, generator=gen, dtype=torch.float64))


def trajectory(n=20, seed=0):
    """A smooth random camera-to-world trajectory: small rotation steps, unit position steps."""
    gen = torch.Generator().manual_seed(seed)
    steps = 0.1 * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    angles = torch.cumsum(steps, 0)
    skew = torch.zeros(n, 3, 3, dtype=torch.float64)
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -angles[:, 2], angles[:, 1], -angles[:, 0]
    rots = random_rotations(1, gen)[0] @ torch.linalg.matrix_exp(skew - skew.transpose(-1, -2))
    out = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    out[:, :3, :3] = rots
    out[:, :3, 3] = torch.cumsum(torch.randn(n, 3, generator=gen, dtype=torch.float64), 0)
    return out


def noisy_similar(c2w, scale=2.5, noise=0.05, seed=1):
    """``c2w`` moved by a random Sim(3), with noise on rotations and positions."""
    gen = torch.Generator().manual_seed(seed)
    R = random_rotations(1, gen)[0]
    t = torch.randn(3, generator=gen, dtype=torch.float64)
    out = c2w.clone()
    jitter = quaternion_to_matrix(torch.cat([noise * torch.randn(len(c2w), 3, generator=gen, dtype=torch.float64),
                                             torch.ones(len(c2w), 1, dtype=torch.float64)], -1))
    out[:, :3, :3] = R @ c2w[:, :3, :3] @ jitter
    out[:, :3, 3] = scale * (c2w[:, :3, 3] + noise * torch.randn(len(c2w), 3, generator=gen, dtype=torch.float64)) @ R.T + t
    return out


def test_ate_and_rpe_match_evo():
    from evo.core import metrics as em  # a test dependency, an independent implementation
    from evo.core.trajectory import PosePath3D
    from evo.core.units import Unit

    gt = trajectory()
    pred = noisy_similar(gt)
    ref = PosePath3D(poses_se3=[p.numpy() for p in gt])
    est = PosePath3D(poses_se3=[p.numpy() for p in pred])
    est.align(ref, correct_scale=True)
    ape = em.APE(em.PoseRelation.translation_part)
    ape.process_data((ref, est))
    rpe_t = em.RPE(em.PoseRelation.translation_part, delta=1, delta_unit=Unit.frames, all_pairs=False)
    rpe_t.process_data((ref, est))
    rpe_r = em.RPE(em.PoseRelation.rotation_angle_deg, delta=1, delta_unit=Unit.frames, all_pairs=False)
    rpe_r.process_data((ref, est))
    assert metrics.ate(pred, gt) == pytest.approx(ape.get_statistic(em.StatisticsType.rmse), rel=1e-9)
    ours_t, ours_r = metrics.rpe(pred, gt)
    assert ours_t == pytest.approx(rpe_t.get_statistic(em.StatisticsType.rmse), rel=1e-9)
    assert ours_r == pytest.approx(rpe_r.get_statistic(em.StatisticsType.rmse), rel=1e-7)
    assert metrics.ate(pred, gt) > 0.01


def test_ate_is_zero_for_a_similar_trajectory():
    gt = trajectory()
    assert metrics.ate(noisy_similar(gt, noise=0.0), gt) < 1e-9
    assert metrics.rpe(noisy_similar(gt, noise=0.0), gt)[0] < 1e-9


def test_umeyama_recovers_a_similarity():
    gen = torch.Generator().manual_seed(3)
    src = torch.randn(50, 3, generator=gen, dtype=torch.float64)
    R = random_rotations(1, gen)[0]
    dst = 1.7 * src @ R.T + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    s, R_hat, t = metrics.umeyama(src, dst)
    assert s == pytest.approx(1.7) and torch.allclose(R_hat, R) and torch.allclose(t, torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))


def test_relative_errors_hand_computed():
    # Three w2c cameras: rotation about z by 0, 90, 180 degrees, translations along x.
    gt = torch.stack([pose(rot_z(0), [0, 0, 0]), pose(rot_z(90), [1, 0, 0]), pose(rot_z(180), [2, 0, 0])])
    pred = torch.stack([pose(rot_z(0), [0, 0, 0]), pose(rot_z(80), [1, 0, 0]), pose(rot_z(180), [2, 0, 0])])
    rot, _ = metrics.relative_pose_errors(pred, gt)
    assert rot.tolist() == pytest.approx([10.0, 0.0, 10.0], abs=1e-9)  # pairs (0,1), (0,2), (1,2)

    # Identity rotations: the relative translation is t_j - t_i; direction errors 30 and 170 -> 10 folded.
    gt_t = torch.stack([pose(torch.eye(3), [0, 0, 0]), pose(torch.eye(3), [1, 0, 0])])
    for deg, want in ((30, 30), (170, 10)):
        a = math.radians(deg)
        pred_t = torch.stack([pose(torch.eye(3), [0, 0, 0]), pose(torch.eye(3), [math.cos(a), math.sin(a), 0])])
        assert metrics.relative_pose_errors(pred_t, gt_t)[1].item() == pytest.approx(want, abs=1e-9)


def vggt_style_errors(pred_w2c, gt_w2c):
    """VGGT's evaluation written out pair by pair in numpy (evaluation/test_co3d.py): pairs
    i < j, relative pose E_i inv(E_j), rotation angle from the quaternion dot product,
    translation angle of |cos| (the 180-degree fold), 90 degrees for a zero translation."""
    pred, gt = pred_w2c.numpy(), gt_w2c.numpy()
    rot, trans, old_trans = [], [], []
    for i in range(len(pred)):
        for j in range(i + 1, len(pred)):
            a, b = pred[i] @ np.linalg.inv(pred[j]), gt[i] @ np.linalg.inv(gt[j])
            qa, qb = matrix_to_quaternion(a[:3, :3]), matrix_to_quaternion(b[:3, :3])
            rot.append(math.degrees(math.acos(min(1.0, max(-1.0, 2 * float(qa @ qb) ** 2 - 1)))))
            trans.append(folded_angle(a[:3, 3], b[:3, 3]))
            old_a, old_b = pred[j] @ np.linalg.inv(pred[i]), gt[j] @ np.linalg.inv(gt[i])
            old_trans.append(folded_angle(old_a[:3, 3], old_b[:3, 3]))
    return np.array(rot), np.array(trans), np.array(old_trans)


def matrix_to_quaternion(R):
    """Unit quaternion (w, x, y, z) of a rotation matrix, from the largest diagonal pivot."""
    m = [R[0, 0] + R[1, 1] + R[2, 2], R[0, 0], R[1, 1], R[2, 2]]
    k = int(np.argmax(m))
    if k == 0:
        w = math.sqrt(1 + m[0]) / 2
        q = [w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)]
    else:
        i, j, l = k - 1, k % 3, (k + 1) % 3
        x = math.sqrt(1 + 2 * R[i, i] - m[0]) / 2
        q = [0.0] * 4
        q[0], q[1 + i], q[1 + j], q[1 + l] = (R[l, j] - R[j, l]) / (4 * x), x, (R[j, i] + R[i, j]) / (4 * x), (R[l, i] + R[i, l]) / (4 * x)
    return np.array(q)


def folded_angle(a, b):
    norms = np.linalg.norm(a) * np.linalg.norm(b)
    if norms < 1e-12:
        return 90.0
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)) / norms)))


def test_relative_errors_follow_vggts_pair_convention():
    """Non-trivial rotations and translations, where E_i E_j^-1 and its inverse disagree."""
    gen = torch.Generator().manual_seed(7)
    gt = torch.linalg.inv(trajectory(6, seed=3))
    noise = quaternion_to_matrix(torch.cat([0.15 * torch.randn(6, 3, generator=gen, dtype=torch.float64),
                                            torch.ones(6, 1, dtype=torch.float64)], -1))
    pred = gt.clone()
    pred[:, :3, :3] = noise @ gt[:, :3, :3]
    pred[:, :3, 3] = gt[:, :3, 3] + 0.3 * torch.randn(6, 3, generator=gen, dtype=torch.float64)
    pred[2, :3, 3] = pred[4, :3, 3] = 0  # E_2 E_4^-1 translates by zero
    want_rot, want_trans, old_trans = vggt_style_errors(pred, gt)
    rot, trans = metrics.relative_pose_errors(pred, gt)
    np.testing.assert_allclose(rot.numpy(), want_rot, atol=1e-6)
    np.testing.assert_allclose(trans.numpy(), want_trans, atol=1e-6)
    assert trans[10].item() == pytest.approx(90.0) and want_trans[10] == 90.0  # pair (2, 4): no direction
    assert np.abs(old_trans - want_trans).max() > 1.0  # the inverse convention would fail this test

    worst = np.maximum(want_rot, want_trans)
    for limit in (5, 30):
        histogram, _ = np.histogram(worst, bins=np.arange(limit + 1))
        want_auc = 100 * np.mean(np.cumsum(histogram / len(worst)))
        assert metrics.pose_auc(rot, trans, limit) == pytest.approx(want_auc, abs=1e-9)


def test_auc_bins_as_vggts_histogram():
    """Integer-degree bins [k, k+1), the last one closed: an error of exactly 30 counts at 30."""
    rot = torch.tensor([1.0, 29.0, 30.0, 31.0])
    trans = torch.zeros(4)
    histogram, _ = np.histogram(rot.numpy(), bins=np.arange(31))
    assert metrics.pose_auc(rot, trans, 30) == pytest.approx(100 * np.mean(np.cumsum(histogram / 4)))
    assert metrics.pose_auc(rot, trans, 30) == pytest.approx(100 * (29 + 1 + 1) / (4 * 30))


def test_accuracies_and_auc_hand_computed():
    rot = torch.tensor([0.5, 2.5, 10.0])
    trans = torch.tensor([0.2, 0.1, 40.0])
    assert metrics.rra(rot, 3) == pytest.approx(200 / 3)
    assert metrics.rta(trans, 1) == pytest.approx(200 / 3)
    # max errors 0.5, 2.5, 40: under 1 -> 1/3, under 2 -> 1/3, under 3 -> 2/3
    assert metrics.pose_auc(rot, trans, 3) == pytest.approx(100 * (1 / 3 + 1 / 3 + 2 / 3) / 3)
    assert metrics.pose_auc(rot, trans, 30) == pytest.approx(100 * (30 + 28) / (3 * 30))  # 0.5 under all 30, 2.5 under 3..30


def test_relative_errors_are_invariant_to_the_global_frame():
    c2w = trajectory(8)
    pred_c2w = noisy_similar(c2w, scale=1.0, noise=0.1, seed=4)
    moved = noisy_similar(pred_c2w, scale=3.0, noise=0.0, seed=5)  # a global Sim(3) of the prediction
    w2c = torch.linalg.inv
    a = metrics.relative_pose_errors(w2c(pred_c2w), w2c(c2w))
    b = metrics.relative_pose_errors(w2c(moved), w2c(c2w))
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, atol=1e-6, rtol=0)
    assert a[0].max() > 1


def test_point_metrics_identical_and_shifted():
    grid = torch.stack(torch.meshgrid(torch.arange(6.0), torch.arange(6.0), torch.arange(6.0), indexing="ij"), -1).reshape(-1, 3)
    same = metrics.point_cloud_metrics(grid, grid)
    assert all(same[k] == 0 for k in ("acc_mean", "acc_median", "comp_mean", "comp_median"))
    shifted = metrics.point_cloud_metrics(grid + torch.tensor([0.2, 0, 0]), grid)
    assert shifted["acc_mean"] == pytest.approx(0.2) and shifted["comp_median"] == pytest.approx(0.2)
    # Completion is larger: the slab x = 0 has no predicted neighbour closer than 0.2, x = 5 none closer than 0.2 either.
    assert shifted["comp_mean"] == pytest.approx(0.2)


def test_normals_and_normal_consistency_of_a_plane():
    v, u = torch.meshgrid(torch.arange(8.0), torch.arange(10.0), indexing="ij")
    plane = torch.stack([u, v, 0.3 * u + 0.1 * v], -1)
    normals = metrics.normals_from_point_map(plane)
    want = torch.nn.functional.normalize(torch.tensor([-0.3, -0.1, 1.0]), dim=0)
    assert torch.allclose(normals.abs(), want.abs().expand_as(normals), atol=1e-6)
    flipped = metrics.point_cloud_metrics(plane.reshape(-1, 3), plane.reshape(-1, 3), -normals, normals)
    assert flipped["nc_mean"] == pytest.approx(1.0) and flipped["nc_median"] == pytest.approx(1.0)
    tilted = metrics.normals_from_point_map(torch.stack([u, v, 0 * u], -1))
    assert metrics.point_cloud_metrics(plane.reshape(-1, 3), plane.reshape(-1, 3), tilted, normals)["nc_mean"] == pytest.approx(want[2].item())


def test_align_point_maps_undoes_a_similarity():
    gen = torch.Generator().manual_seed(7)
    gt = torch.randn(2, 4, 5, 3, generator=gen, dtype=torch.float64)
    R = random_rotations(1, gen)[0]
    pred = 0.5 * gt @ R.T + 3.0
    torch.testing.assert_close(metrics.align_point_maps(pred, gt), gt)


def nearest_by_numpy(query, points):
    """Oracle: every distance with numpy, summed x, y, z in order as a KD-tree does."""
    q, p = query.numpy(), points.numpy()
    diff = q[:, None, :] - p[None]
    dist = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2 + diff[..., 2] ** 2)
    return dist.min(1), dist.argmin(1)


def noisy_clouds(n=3000, m=2000, seed=0):
    gen = torch.Generator().manual_seed(seed)
    points = torch.rand(m, 3, generator=gen, dtype=torch.float64)
    query = torch.cat([points[: n // 2] + 0.01 * torch.randn(n // 2, 3, generator=gen, dtype=torch.float64),
                       torch.rand(n - n // 2, 3, generator=gen, dtype=torch.float64) * 1.2 - 0.1])
    return query, points


def test_kdtree_equals_brute_force_exactly():
    query, points = noisy_clouds()
    want_dist, want_index = nearest_by_numpy(query, points)
    dist, index = metrics.nearest_neighbours(query, points, backend="kdtree")
    assert np.array_equal(dist.numpy(), want_dist) and np.array_equal(index.numpy(), want_index)
    brute_dist, brute_index = metrics.nearest_neighbours(query, points, backend="brute")
    assert torch.equal(brute_index, index)
    # torch's vectorised sqrt may round the last bit differently from numpy's: one ulp at most.
    assert (brute_dist - dist).abs().max().item() <= 2 * np.finfo(np.float64).eps * dist.max().item()
    assert metrics.nearest_neighbours(query, points)[1].equal(index)  # auto is the KD-tree


def test_identical_clouds_give_exactly_zero_with_either_backend():
    query, _ = noisy_clouds(seed=1)
    for backend in ("kdtree", "brute"):
        found = metrics.point_cloud_metrics(query, query.clone(), backend=backend)
        assert all(found[k] == 0.0 for k in ("acc_mean", "acc_median", "comp_mean", "comp_median")), backend


def test_point_cloud_metrics_agree_across_backends():
    query, points = noisy_clouds(seed=2)
    normals_q = torch.nn.functional.normalize(torch.randn(len(query), 3, dtype=torch.float64), dim=-1)
    normals_p = torch.nn.functional.normalize(torch.randn(len(points), 3, dtype=torch.float64), dim=-1)
    a = metrics.point_cloud_metrics(query, points, normals_q, normals_p, backend="kdtree")
    b = metrics.point_cloud_metrics(query, points, normals_q, normals_p, backend="brute")
    assert a.keys() == b.keys() and all(a[k] == pytest.approx(b[k], rel=1e-14) for k in a)
    assert a["acc_mean"] > 0.005 and a["comp_mean"] > 0.005


def test_nearest_neighbours_errors_are_clear(monkeypatch):
    query, points = noisy_clouds(10, 10)
    with pytest.raises(ValueError, match="backend must be one of auto, kdtree, brute"):
        metrics.nearest_neighbours(query, points, backend="faiss")
    bad = points.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="gt_xyz has 1 points with non-finite"):
        metrics.point_cloud_metrics(query, bad)
    with pytest.raises(ValueError, match="pred_xyz is an empty point cloud"):
        metrics.point_cloud_metrics(query[:0], points)
    monkeypatch.setitem(sys.modules, "scipy.spatial", None)  # as if scipy were not installed
    with pytest.raises(ImportError, match=r"avggt\[metrics\]"):
        metrics.nearest_neighbours(query, points)
    assert metrics.nearest_neighbours(query, points, backend="brute")[0].shape == (10,)


def surface(n=40):
    """A curved, asymmetric height field on [0, 1]^2 as a point map [n, n, 3]: it pins all six
    rigid degrees of freedom, so ICP has one answer."""
    v, u = torch.meshgrid(torch.linspace(0, 1, n, dtype=torch.float64), torch.linspace(0, 1, n, dtype=torch.float64), indexing="ij")
    return torch.stack([u, v, 0.3 * torch.sin(3 * u) + 0.2 * torch.cos(2 * v) + 0.1 * u * v], -1)


def test_icp_undoes_a_known_rigid_offset():
    target = surface(60).reshape(-1, 3)  # grid step 0.017: the offset below moves points by less
    axis = torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64), dim=0)
    angle = math.radians(2.0)
    skew = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=torch.float64)
    R = torch.linalg.matrix_exp(angle * skew)
    t = torch.tensor([0.01, -0.005, 0.0075], dtype=torch.float64)
    source = (target - t) @ R  # the target moved by the inverse of (R, t): ICP must find (R, t)
    transform, fit = metrics.icp(source, target, max_distance=0.1)
    torch.testing.assert_close(transform[:3, :3], R, atol=1e-9, rtol=0)
    torch.testing.assert_close(transform[:3, 3], t, atol=1e-9, rtol=0)
    assert fit["fitness"] == 1.0 and fit["inlier_rmse"] < 1e-9 and 1 < fit["iterations"] < 30
    one_round, _ = metrics.icp(source, target, max_distance=0.1, iterations=1)
    assert (one_round[:3, 3] - t).norm() > 1e-4  # a single round is not enough: the loop matters
    with pytest.raises(ValueError, match="no source point within max_distance=0.001"):
        metrics.icp(source + 1.0, target, max_distance=0.001)


def test_point_metrics_icp_refines_an_alignment_pulled_by_outliers():
    """Nine far-off pixels pull the least-squares Sim(3) off the surface; ICP (pi3's protocol)
    pairs by distance, ignores them beyond its threshold and moves the rest back."""
    from avggt.eval import point_metrics

    gt = surface(48)[None]
    pred = gt.clone()
    pred[:, :3, :3, 2] += 2.0
    valid = torch.ones(gt.shape[:-1], dtype=torch.bool)
    plain = point_metrics(pred, gt, valid, stride=1)
    refined = point_metrics(pred, gt, valid, stride=1, icp_threshold=0.1)
    assert "ICP_fitness" not in plain and refined["ICP_fitness"] == pytest.approx(1 - 9 / 48**2)
    assert plain["Acc_med"] > 0.01 and refined["Acc_med"] < 0.6 * plain["Acc_med"], (plain["Acc_med"], refined["Acc_med"])
