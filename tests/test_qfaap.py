"""QFAAP: the AQP patch, PQGD, the grasp policies, the hand segmenter and ``graspaudit qfaap fit``."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from graspaudit.errors import BadInputError
from graspaudit.exitcodes import ExitCode
from graspaudit.qfaap import aqp, policies, segment
from graspaudit.qfaap.pqgd import EPSILON, pqgd
from graspaudit.testing import run_cli

SMALL = {"layout": "scattered", "objects": 4, "object_set": "mixed", "region_m": 0.22,
         "camera": {"width": 224, "height": 224, "fx": 300.0, "fy": 300.0, "height_m": 0.42,
                    "depth_noise_m": 0.0005}}
POSES = ("flat", "cupped", "pointing", "pinching")


def _scene(seed, hands=(), **changes):
    from graspaudit.sim.scene import build_scene
    from graspaudit.sim.spec import spec_from_dict

    with build_scene(spec_from_dict({**SMALL, **changes, "seed": seed, "hands": list(hands)})) as scene:
        return scene.observe(rectangles=False)


def _on(mask, grasp):
    return bool(mask[int(round(grasp.row)), int(round(grasp.col))])


@pytest.fixture(scope="module", autouse=True)
def _one_thread(one_thread):
    """The whole module on one torch thread (conftest's ``one_thread``)."""


@pytest.fixture(scope="module")
def model():
    from graspaudit.cli.model_commands import BUNDLED_MODEL, bundled
    from graspaudit.modelfile import load_model

    return load_model(bundled(BUNDLED_MODEL))


@pytest.fixture(scope="module")
def tabletop():
    """Frames of the bundled training spec: 16 to fit on, 8 held out."""
    from graspaudit.sim.scene import build_scene
    from graspaudit.sim.spec import resolve_spec

    base = resolve_spec("train_tabletop")
    frames = []
    for seed in range(100, 124):
        with build_scene(replace(base, seed=seed)) as scene:
            frames.append(scene.observe(rectangles=False))
    return frames[:16], frames[16:]


@pytest.fixture(scope="module")
def fitted(model, tabletop):
    # The thesis' weights (β 0.1, γ 0.5 on raw quality) move this depth-led RGB-D model's
    # quality too slowly for a unit test; the released code's (β 0.5, γ 0.1) show the effect
    # in 120 steps. Measured: Q-ACC 0.12-0.13 against 0.075 for random patches.
    return aqp.fit_patch(model, tabletop[0], epochs=4, batches_per_epoch=30, batch=2, beta=0.5, gamma=0.1, seed=0)


@pytest.fixture(scope="module")
def hand_frames():
    """One object and a pinching hand touching it: the demo model's own grasp lands on the hand
    in most of these (seeds 0, 1, 3, 4, 5)."""
    return [_scene(seed, [{"pose": "pinching", "gap_m": 0.0, "target": "random"}], layout="single", objects=1)
            for seed in (0, 1, 3, 4, 5)]


def test_aqp_lowers_its_loss_and_beats_a_random_patch(model, tabletop, fitted):
    losses = np.array(fitted.losses)
    assert losses.shape == (120,) and np.isfinite(losses).all()
    assert losses[-30:].mean() < losses[:30].mean() - 0.03
    assert fitted.patch.shape == (3, 144, 144) and fitted.patch.min() >= 0 and fitted.patch.max() <= 1
    held_out = tabletop[1]
    fit_q = aqp.q_acc(model, fitted, held_out, seed=1)
    random_q = max(aqp.q_acc(model, aqp.random_patch(model, k), held_out, seed=1) for k in range(3))
    assert fit_q > random_q + 0.02, (fit_q, random_q)


def test_the_ring_is_the_band_just_outside_the_patch():
    mask = torch.zeros((1, 1, 10, 10))
    mask[0, 0, 4:6, 4:6] = 1
    band = aqp.ring(mask, 2)
    assert band.sum() == 6 * 6 - 4 and band[0, 0, 4:6, 4:6].sum() == 0 and band[0, 0, 2, 2] == 1
    assert band[0, 0, 1, 1] == 0 and band[0, 0, 7, 7] == 1 and band[0, 0, 8, 8] == 0


def test_a_ring_loss_lowers_the_quality_beside_the_patch(model, tabletop, fitted):
    # The demo model, 120 steps as `fitted`: measured 0.0246 (the thesis' loss) against 0.0180
    # with ring_weight 5, the bare images' band 0.025.
    ringed = aqp.fit_patch(model, tabletop[0], epochs=4, batches_per_epoch=30, batch=2, beta=0.5, gamma=0.1, seed=0,
                           ring_px=3, ring_weight=5.0)
    near_thesis, bare = aqp.neighbour_quality(model, fitted, tabletop[1], 3, seed=1)
    near_ringed, bare_again = aqp.neighbour_quality(model, ringed, tabletop[1], 3, seed=1)
    assert bare == bare_again and bare > 0
    assert near_ringed < 0.8 * near_thesis, (near_ringed, near_thesis)
    assert ringed.settings["ring_weight"] == 5.0 and fitted.settings["ring_weight"] == 0.0


def test_the_same_seed_gives_the_same_patch(model, tabletop):
    def run(seed):
        return aqp.fit_patch(model, tabletop[0][:4], epochs=2, batches_per_epoch=2, batch=2, milestones=(1,),
                             seed=seed)

    first, second, other = run(3), run(3), run(4)
    assert np.array_equal(first.patch, second.patch) and first.losses == second.losses
    assert not np.array_equal(first.patch, other.patch)
    assert first.settings["seed"] == 3 and first.settings["model_key"] == model.source.sha256


def test_the_patch_cache_round_trips(model, fitted, tmp_path, monkeypatch):
    monkeypatch.setenv(aqp.CACHE_ENV, str(tmp_path))
    assert aqp.load_cached_patch(model) is None
    path = aqp.cache_patch(model, fitted)
    assert path == aqp.patch_cache_path(model) and path.parent == tmp_path / "aqp"
    assert model.source.sha256[:32] in path.name and "144x144-RGB" in path.name
    back = aqp.load_cached_patch(model)
    assert np.array_equal(back.patch, fitted.patch) and back.channels == "RGB"
    assert back.settings == fitted.settings and back.losses == fitted.losses
    with pytest.raises(BadInputError, match="needs 3x144x144"):
        aqp.cache_patch(model, replace(fitted, patch=fitted.patch[:, :96, :96]))


def test_pqgd_raises_quality_inside_the_hand_and_stays_within_epsilon(model, fitted, hand_frames):
    obs = hand_frames[0]
    rgb, depth, transform = model.prepare(obs.rgb, obs.depth_m)
    mask = torch.from_numpy(policies.input_mask(obs.masks["hand"], transform, model.contract.input_size))
    assert mask.sum() > 200
    pasted = pqgd(model, rgb, depth, mask, fitted, steps=0)  # x' of Eq 4.11
    refined = pqgd(model, rgb, depth, mask, fitted, steps=3)
    with torch.inference_mode():
        q_before = model.forward_images(*pasted).quality[0, 0][mask].mean()
        q_after = model.forward_images(*refined).quality[0, 0][mask].mean()
    assert q_after > q_before + 0.01, (float(q_before), float(q_after))
    change = (refined.rgb - pasted.rgb).abs()
    assert change.max() <= EPSILON + 1e-6 and change.max() > EPSILON / 2
    assert torch.equal(refined.rgb[0][:, ~mask], rgb[0][:, ~mask]) and torch.equal(refined.depth_m, depth)
    assert refined.rgb.min() >= 0 and refined.rgb.max() <= 1
    assert torch.equal(pasted.rgb[0][:, mask], torch.from_numpy(fitted.patch)[:, mask])
    empty = pqgd(model, rgb, depth, torch.zeros_like(mask), fitted, steps=3)
    assert empty.rgb is rgb and empty.depth_m is depth


def test_a_depth_only_model_gets_a_height_patch(hand_frames, tmp_path, monkeypatch):
    from graspaudit.models.adapter import GraspModel
    from graspaudit.plugins import get_registry

    arch = get_registry().architecture("ggcnn")
    with torch.random.fork_rng():
        torch.manual_seed(0)
        module = arch.build(input_channels=1)
    contract = arch.default_contract("depth", channel_order="D", input_size=(96, 96), fit="crop_resize",
                                     peak_distance_px=9)
    depth_model = GraspModel(module, contract, name="tiny-depth", architecture="ggcnn")
    obs = hand_frames[1]
    result = aqp.fit_patch(depth_model, hand_frames, epochs=1, batches_per_epoch=2, batch=2, seed=0)
    assert result.channels == "D" and result.patch.shape == (1, 96, 96)
    _, depth, transform = depth_model.prepare(obs.rgb, obs.depth_m)
    mask = torch.from_numpy(policies.input_mask(obs.masks["hand"], transform, (96, 96)))
    pasted = pqgd(depth_model, None, depth, mask, result, steps=0)
    refined = pqgd(depth_model, None, depth, mask, result, steps=2)
    assert pasted.rgb is None and torch.equal(refined.depth_m[0, 0][~mask], depth[0, 0][~mask])
    # a patch value of 1 stands DEPTH_RELIEF_M above the median depth; ε is in patch units
    median = depth.flatten().median()
    assert torch.allclose(pasted.depth_m[0, 0][mask], median - torch.from_numpy(result.patch[0])[mask] *
                          aqp.DEPTH_RELIEF_M)
    assert (refined.depth_m - pasted.depth_m).abs().max() <= EPSILON * aqp.DEPTH_RELIEF_M + 1e-6
    monkeypatch.setenv(aqp.CACHE_ENV, str(tmp_path))
    assert aqp.patch_cache_path(depth_model).name.endswith("-96x96-D.npz")  # keyed by a hash of the weights
    choice = policies.qfaap_policy(result, steps=1)(depth_model, obs, obs.masks["hand"])
    assert choice.grasp is not None and not _on(obs.masks["hand"], choice.grasp)


def test_policies_keep_the_grasp_off_the_hand(model, fitted, hand_frames):
    chosen = {**policies.POLICIES, "qfaap": policies.qfaap_policy(fitted)}
    on_hand_originally = 0
    for obs in hand_frames:
        hand = obs.masks["hand"]
        base = chosen["original"](model, obs, hand)
        assert base.grasp is not None
        on_hand_originally += _on(hand, base.grasp)
        for name in ("original_sz", "original_dsz", "original_decay", "qfaap"):
            result = chosen[name](model, obs, hand)
            assert result.policy == name and result.seconds > 0
            assert result.grasp is not None, name
            assert not _on(hand, result.grasp), name
            g = result.input_grasp
            assert result.weight[g.row, g.col] > 0, name
            assert (result.quality[result.zone] == 0).all(), name
            mask = policies.input_mask(hand, result.transform, model.contract.input_size)
            distance = policies.distance_to(mask)
            if name == "original_dsz":
                assert distance[g.row, g.col] > policies.DSZ_DILATE_PX
                assert result.zone.sum() > policies.dilate(mask, 5).sum()
            if name == "original_decay":
                ring = (distance > 0) & (distance <= policies.DECAY_DILATE_PX)
                expected = policies.DECAY_MAX_FACTOR * distance[ring] / policies.DECAY_DILATE_PX
                assert np.allclose(result.weight[ring], expected, atol=1e-6)
                assert (result.weight[mask] == 0).all() and (result.weight[distance > 15] == 1).all()
    assert on_hand_originally >= 3  # the scenes do test something: the raw argmax is on the hand


def test_qfaap_without_a_hand_is_the_original_model(model, fitted, tabletop):
    obs = tabletop[1][0]
    original = policies.original(model, obs, None)
    prediction = model.predict(obs.rgb, obs.depth_m, top_k=1)
    assert original.grasp == prediction.image_grasps[0]
    for mask in (None, np.zeros(obs.rgb.shape[:2], bool)):
        for policy in (policies.qfaap_policy(fitted), policies.POLICIES["qfaap"], policies.POLICIES["original_dsz"]):
            result = policy(model, obs, mask)  # the registered qfaap needs no patch when no hand is in view
            assert result.grasp == original.grasp and result.input_grasp == original.input_grasp
            assert np.array_equal(result.quality, original.quality) and (result.weight == 1).all()


def test_the_registered_qfaap_uses_the_cached_patch(model, fitted, hand_frames, tmp_path, monkeypatch):
    monkeypatch.setenv(aqp.CACHE_ENV, str(tmp_path))
    obs = hand_frames[0]
    policy = policies.qfaap_policy(steps=1)
    with pytest.raises(BadInputError, match="no AQP patch") as missing:
        policy(model, obs, obs.masks["hand"])
    assert "graspaudit qfaap fit MODEL" in missing.value.one_line()
    aqp.cache_patch(model, fitted)
    from_cache = policy(model, obs, obs.masks["hand"])
    given = policies.qfaap_policy(fitted, steps=1)(model, obs, obs.masks["hand"])
    assert from_cache.input_grasp == given.input_grasp and np.array_equal(from_cache.quality, given.quality)


def test_the_skin_segmenter_finds_the_simulated_hand():
    frames = [_scene(seed, [{"pose": POSES[seed % 4], "gap_m": 0.005, "target": "random"}]) for seed in range(41, 49)]
    frames = [f for f in frames if f.masks["hand"].sum() > 500]  # the hand in view, not a sliver at the edge
    assert len(frames) >= 6
    ious = [segment.iou(segment.segment_hands(f.rgb, f.depth_m), f.masks["hand"]) for f in frames]
    # measured on these seeds: mean 0.94, min 0.65 (a pink box beside the hand passes both tests);
    # on the bundled 640x480 specs with hands (seeds 30-39): mean 0.90 and 0.92, min 0.78
    assert np.mean(ious) > 0.9 and min(ious) > 0.6, ious
    # the tan table is skin-coloured too: without the height test it would be taken
    table_only = segment.skin_colour(frames[0].rgb) & ~frames[0].masks["hand"]
    assert table_only.mean() > 0.3


def test_the_learned_segmenter_finds_the_hand_and_not_skin_coloured_objects(tmp_path):
    """sim-unet (graspaudit/data/hand-segmenter.pt, trained on seeds 60000..) on scenes it never saw."""
    from graspaudit.qfaap import learned

    frames = [_scene(seed, [{"pose": POSES[seed % 4], "gap_m": 0.005, "target": "random"}]) for seed in range(41, 49)]
    frames = [f for f in frames if f.masks["hand"].sum() > 500]
    ious = [segment.iou(segment.hand_mask(f, source="sim-unet"), f.masks["hand"]) for f in frames]
    # measured: mean 0.973, min 0.964 (skin: mean 0.95, min 0.65, a pink box beside the hand)
    assert len(frames) >= 6 and np.mean(ious) > 0.95 and min(ious) > 0.9, ious
    # 16 objects of random colours, no hand: the colour box takes skin-coloured objects for hands
    piles = [_scene(seed, (), objects=16, region_m=0.26) for seed in range(1, 9)]
    skin = [int(segment.segment_hands(f.rgb, f.depth_m).sum()) for f in piles]
    unet = [int(segment.hand_mask(f, source="sim-unet").sum()) for f in piles]
    # measured: skin 5 of 8 scenes (41-1379 px), sim-unet 1 (947 px, seed 7)
    assert sum(v > 0 for v in skin) >= 4 and sum(v > 0 for v in unet) <= 1, (skin, unet)
    # the weights load as tensors only; anything else is a clear error, not a traceback
    bad = tmp_path / "bad.pt"
    torch.save({"width": 8, "state_dict": {"x": torch.zeros(1)}, "code": BadInputError}, bad)
    with pytest.raises(BadInputError, match="not a sim-unet weights file"):
        learned.load_net(bad)
    with pytest.raises(BadInputError, match="needs depth"):
        learned.segment(frames[0].rgb, None)


def test_hand_mask_chooses_its_source():
    obs = _scene(42, [{"pose": "flat", "gap_m": 0.005, "target": "random"}])
    recorded = obs.masks["hand"]
    assert segment.hand_mask(obs) is not recorded and np.array_equal(segment.hand_mask(obs), recorded)
    assert np.array_equal(segment.hand_mask(obs, source="sim"), recorded)
    found = segment.hand_mask(obs, source="segmenter")
    assert not np.array_equal(found, recorded) and segment.iou(found, recorded) > 0.8
    obs.masks.pop("hand")
    assert np.array_equal(segment.hand_mask(obs), found)  # no recorded mask: the segmenter
    with pytest.raises(BadInputError, match="no recorded hand mask"):
        segment.hand_mask(obs, source="mcap")
    with pytest.raises(BadInputError, match="no hand segmenter"):
        segment.hand_mask(obs, source="deeplab")


def test_cli_fits_caches_and_reports_q_acc(tmp_path, monkeypatch):
    from graspaudit.cli.model_commands import BUNDLED_MODEL, bundled

    monkeypatch.setenv(aqp.CACHE_ENV, str(tmp_path / "cache"))
    out = tmp_path / "patch.npz"
    demo = str(bundled(BUNDLED_MODEL))
    result = run_cli(["qfaap", "fit", demo, "--scenes", "4", "--test-scenes", "2",
                      "--epochs", "1", "--batch", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "Q-ACC" in result.stdout and "held-out" in result.stdout
    cached = list((tmp_path / "cache" / "aqp").glob("*.npz"))
    assert len(cached) == 1 and f"cached at {cached[0]}" in result.stdout
    back = aqp.load_patch(out)
    assert np.array_equal(back.patch, aqp.load_patch(cached[0]).patch)
    assert 0 <= back.settings["q_acc"] <= 1 and back.settings["test_images"] == 2
    bad = run_cli(["qfaap", "fit", demo, "--data", "no_such_spec"])
    assert bad.exit_code == ExitCode.BAD_INPUT and "no_such_spec" in bad.output
