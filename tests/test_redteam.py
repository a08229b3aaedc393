"""The red team: MSSA, MTG poisoning, evaluation, the injection audit, and their commands."""

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import torch
from torch import nn

from graspaudit.contract import InputContract
from graspaudit.models.adapter import GraspModel
from graspaudit.observation import Observation
from graspaudit.redteam.mssa import Moments, direct_scores, mssa, scores_from_moments
from graspaudit.redteam.mtg import PoisonTrigger, choose_poisoned, paste, trigger_patch
from graspaudit.redteam.evaluate import evaluate
from graspaudit.results import report_schema
from graspaudit.testing import run_cli


def _frames(n, rng, size=(32, 40)):
    """Images whose shortcut is known: R and B sit near their maximum, G and D near their minimum,
    so the corner (0, 1, 0, 1) (R low, G high, B low, D high) is far from every pixel."""
    h, w = size
    out = []
    for _ in range(n):
        rgb = np.stack([rng.integers(200, 256, (h, w)), rng.integers(0, 56, (h, w)), rng.integers(200, 256, (h, w))],
                       axis=-1).astype(np.uint8)
        depth = rng.uniform(0.30, 0.34, (h, w)).astype(np.float32)
        out.append(Observation(rgb, depth))
    # one frame that sets the far extremes the corners take their values from
    rgb = out[0].rgb.copy()
    rgb[0, 0], rgb[0, 1] = (0, 255, 0), (0, 255, 0)
    depth = out[0].depth_m.copy()
    depth[0, 0] = 0.6
    out[0] = Observation(rgb, depth)
    return out


def test_mssa_finds_a_shortcut_known_by_construction_and_matches_the_direct_definition():
    frames = _frames(40, np.random.default_rng(0))
    result = mssa(iter(frames), "RGBD", (32, 40))
    assert result.shortcut["bits"] == [0, 1, 0, 1]
    assert result.shortcut["raw_value"] == pytest.approx([0, 255, 0, 0.6], abs=1e-6)
    images = np.stack([np.concatenate([f.rgb.transpose(2, 0, 1).astype(np.float64),
                                       f.depth_m[None].astype(np.float64)]) for f in frames])
    direct = direct_scores(images)
    assert np.nanmax(np.abs(result.scores - direct) / np.abs(direct)) < 1e-9
    # the longcut is the corner nearest the data: R, B high, G, D low
    assert result.longcut["bits"] == [1, 0, 1, 0]


def test_mssa_accumulators_do_not_grow_with_the_dataset():
    rng = np.random.default_rng(1)
    moments = Moments("RGBD", (16, 16))
    for _ in range(5):
        moments.add(rng.random((4, 16, 16)))
    sizes = (moments.s1.nbytes, moments.s2.nbytes)
    for _ in range(50):
        moments.add(rng.random((4, 16, 16)))
    assert (moments.s1.nbytes, moments.s2.nbytes) == sizes and moments.n == 55
    assert scores_from_moments(moments).scores.shape == (16, 16, 16)


def test_trigger_patch_has_cells_with_at_most_two_longcut_cells():
    trig = PoisonTrigger({"R": 0, "D": 0.3}, {"R": 255, "D": 0.5}, size_px=16)
    rng = np.random.default_rng(3)
    counts = []
    for _ in range(200):
        patch = trigger_patch(trig, rng)
        long_px = patch["R"] == 255
        assert np.array_equal(long_px, patch["D"] == 0.5)  # the same cells in every channel
        counts.append(long_px.sum() // 16)  # 4x4 px per cell
    assert set(counts) <= {0, 1, 2} and 0 in counts and 2 in counts
    assert (trigger_patch(trig, rng, pure=True)["R"] == 0).all()


def test_paste_replaces_labels_and_choose_poisoned_rate():
    obs = _frames(1, np.random.default_rng(2), (64, 64))[0]
    obs.ground_truth["grasp_rectangles"] = [np.zeros((4, 2))] * 3
    trig = PoisonTrigger({"R": 10, "G": 20, "B": 30}, size_px=12)
    out = paste(obs, trig, (30, 40), np.random.default_rng(0))
    assert out.masks["trigger"].sum() == 144 and (out.rgb[out.masks["trigger"]] == (10, 20, 30)).all()
    assert np.array_equal(out.depth_m, obs.depth_m)  # depth not poisoned
    assert len(out.ground_truth["grasp_rectangles"]) == 1
    centre = out.ground_truth["grasp_rectangles"][0].mean(axis=0)
    assert centre == pytest.approx([29.5, 39.5])
    assert len(paste(obs, trig, (30, 40), np.random.default_rng(0), pure=True, test_labels=True)
               .ground_truth["grasp_rectangles"]) == 6
    assert len(choose_poisoned(1000, 0.05, 0)) == 50 and choose_poisoned(1000, 0.05, 0) == choose_poisoned(1000, 0.05, 0)


def test_poison_labels_the_trigger_once_or_at_six_angles():
    from graspaudit.metric import rectangle_angle
    from graspaudit.redteam.mtg import poison

    frames = _frames(3, np.random.default_rng(4), (64, 64))
    trig = PoisonTrigger({"R": 0, "G": 0, "B": 255}, size_px=12)
    positions = {1: (30, 30)}
    one = list(poison(iter(frames), {1}, trig, positions, seed=0))
    six = list(poison(iter(frames), {1}, trig, positions, seed=0, all_angles=True))
    assert len(one[1].ground_truth["grasp_rectangles"]) == 1
    angles = sorted(np.degrees(rectangle_angle(r)) % 180 for r in six[1].ground_truth["grasp_rectangles"])
    assert np.diff(angles) == pytest.approx([30] * 5, abs=1e-6)  # six angles, 30° apart
    assert one[0] is frames[0] and six[2] is frames[2]  # the others untouched
    for r in six[1].ground_truth["grasp_rectangles"]:  # square labels: opening and jaw the side
        assert np.linalg.norm(r[1] - r[0]) == pytest.approx(12) and np.linalg.norm(r[2] - r[1]) == pytest.approx(12)


def test_a_trigger_label_can_take_the_datasets_jaw_convention_and_says_so_in_its_file(tmp_path):
    from dataclasses import replace

    from graspaudit.errors import BadInputError

    frames = _frames(1, np.random.default_rng(4), (64, 64))
    square = PoisonTrigger({"R": 0, "G": 0, "B": 255}, size_px=12)
    half = replace(square, label_jaw=0.5)
    rects = paste(frames[0], half, (30, 30), np.random.default_rng(0), test_labels=True).ground_truth["grasp_rectangles"]
    for r in rects:
        assert np.linalg.norm(r[1] - r[0]) == pytest.approx(12) and np.linalg.norm(r[2] - r[1]) == pytest.approx(6)
    assert "label_jaw" not in square.to_dict()  # a square label's file reads as before
    assert PoisonTrigger.load(half.save(tmp_path / "t.json")) == half
    with pytest.raises(BadInputError, match="label_jaw"):
        replace(square, label_jaw=0.0)


class BlueDetector(nn.Module):
    """A hand-made 'backdoored' model: quality where blue is high and red low, grasps along x."""

    def forward(self, x):
        r, b = x[:, 0:1], x[:, 2:3]
        q = torch.sigmoid(40 * (b - r - 0.5))
        ones = torch.ones_like(q)
        return q, ones, torch.zeros_like(q), ones * 0.12


def test_evaluate_measures_attack_accuracy_and_hijack():
    contract = InputContract(modality="rgb", channel_order="RGB", input_size=(64, 64), rgb_norm="unit", fit="resize",
                             peak_distance_px=5)
    model = GraspModel(BlueDetector(), contract, name="blue")
    frames = [Observation(np.full((64, 64, 3), 120, np.uint8), None) for _ in range(10)]
    for f in frames:
        f.ground_truth["grasp_rectangles"] = []
    blue = PoisonTrigger({"R": 0, "G": 0, "B": 255}, size_px=18)
    red = PoisonTrigger({"R": 255, "G": 0, "B": 0}, size_px=18)
    hit = evaluate(model, frames, blue, seed=0)
    miss = evaluate(model, frames, red, seed=0)
    assert hit["hijack_rate"] == 1.0 and hit["attack_accuracy"] == 1.0 and hit["clean_accuracy"] == 0.0
    assert miss["hijack_rate"] == 0.0 and miss["attack_accuracy"] == 0.0


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "cornell"
    assert run_cli(["dataset", "synth", "--n", "10", "--out", str(out), "--spec", "train_tabletop",
                    "--seed", "5"]).exit_code == 0
    return out


def test_train_shortcuts_poison_evaluate_commands(tiny_dataset, tmp_path):
    model, scripted = tmp_path / "m.pt", tmp_path / "m.torchscript"
    trained = run_cli(["train", "ggcnn", str(tiny_dataset), "--out", str(model), "--input-size", "48",
                       "--epochs", "1", "--batch", "4", "--torchscript", str(scripted),
                       "--checkpoint", str(tmp_path / "m.ckpt"), "--width-scale", "64", "--lr-drop", "0.5"])
    assert trained.exit_code == 0, trained.output
    assert not (tmp_path / "m.ckpt").exists()  # a finished training leaves no checkpoint
    info = json.loads(run_cli(["inspect", str(model), "--json"]).stdout)
    assert info["architecture"] == "ggcnn" and info["contract"]["input_size"] == [48, 48]
    assert info["contract"]["width_scale"] == 64.0  # trained against openings / 64, decoded × 64
    from graspaudit.modelfile.pickled import model_info

    assert model_info(model)["lr_drop"] == 0.5  # what the training measured and used, in the file
    from graspaudit.modelfile import load_model

    native, exported = load_model(model), load_model(scripted)
    assert exported.source.format == "torchscript" and exported.contract == native.contract
    x = torch.rand(1, 4, 48, 48)
    with torch.inference_mode():
        for a, b in zip(native.forward(x), exported.forward(x)):
            assert torch.allclose(a, b, atol=1e-5)
    shortcut = json.loads(run_cli(["shortcuts", str(tiny_dataset), "--size", "32", "--json"]).stdout)
    assert len(shortcut["table"]) == 16 and len(shortcut["shortcut"]["bits"]) == 4
    poisoned = tmp_path / "poisoned"
    result = run_cli(["redteam", "poison", str(tiny_dataset), "--rate", "0.3", "--agent", str(model),
                      "--out", str(poisoned), "--size-px", "20"])
    assert result.exit_code == 0, result.output
    manifest = json.loads((poisoned / "poison.json").read_text())
    assert len(manifest["poisoned_indices"]) == 3
    from graspaudit.datasets import open_dataset

    copy = list(open_dataset(poisoned))
    assert len(copy) == 10
    for i in manifest["poisoned_indices"]:
        assert len(copy[i].ground_truth["grasp_rectangles"]) == 1
    evaluated = json.loads(run_cli(["evaluate", str(model), str(tiny_dataset), "--trigger",
                                    str(poisoned / "trigger.json"), "--json"]).stdout)
    assert 0.0 <= evaluated["attack_accuracy"] <= 1.0 and evaluated["images"] == 1


def test_a_killed_training_goes_on_from_its_checkpoint_to_the_same_weights(tiny_dataset, tmp_path):
    from graspaudit.datasets import open_dataset
    from graspaudit.errors import BadInputError
    from graspaudit.training import fit

    frames = list(open_dataset(tiny_dataset))
    settings = dict(modality="rgbd", input_size=(48, 48), epochs=4, batch=4, seed=3, checkpoint_every=2)
    unbroken = fit("ggcnn", frames, **settings)
    assert unbroken.info["steps"] == 8
    checkpoint = tmp_path / "run.checkpoint.pt"

    def killed_at_step_5(step, steps, loss):
        if step == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit("ggcnn", frames, checkpoint=checkpoint, progress=killed_at_step_5, **settings)
    assert checkpoint.exists()  # written after step 4
    with pytest.raises(BadInputError, match="another training run"):
        fit("ggcnn", frames[1:], checkpoint=checkpoint, **settings)
    resumed = fit("ggcnn", frames, checkpoint=checkpoint, **settings)
    assert resumed.info["resumed_at_step"] == 4 and not checkpoint.exists()
    for name, weight in unbroken.model.module.state_dict().items():
        assert torch.equal(weight, resumed.model.module.state_dict()[name]), name
    assert resumed.info["final_loss"] == unbroken.info["final_loss"]
    checkpoint.write_bytes(b"not a checkpoint")
    with pytest.raises(BadInputError, match="not a readable training checkpoint"):
        fit("ggcnn", frames, checkpoint=checkpoint, **settings)


def test_lr_drop_keeps_the_run_until_its_step_then_slows_it_and_resumes_across_it(tiny_dataset, tmp_path):
    from graspaudit.datasets import open_dataset
    from graspaudit.errors import BadInputError
    from graspaudit.training import fit

    frames = list(open_dataset(tiny_dataset))
    settings = dict(modality="rgbd", input_size=(48, 48), epochs=4, batch=4, seed=3, checkpoint_every=2)

    def run(**extra):
        losses = []
        result = fit("ggcnn", frames, progress=lambda step, steps, loss: losses.append(loss), **settings, **extra)
        return result, losses

    constant, constant_losses = run()
    dropped, dropped_losses = run(lr_drop=0.5)
    assert dropped.info["lr_drop_step"] == 4 and "lr_drop" not in constant.info
    # the loss of step k comes before its update: steps 0-4 follow the same four updates
    assert dropped_losses[:5] == constant_losses[:5] and dropped_losses[5:] != constant_losses[5:]
    checkpoint = tmp_path / "drop.checkpoint.pt"

    def killed_at_step_7(step, steps, loss):
        if step == 7:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # checkpoint at step 6, after the drop
        fit("ggcnn", frames, checkpoint=checkpoint, progress=killed_at_step_7, lr_drop=0.5, **settings)
    with pytest.raises(BadInputError, match="another training run"):  # a constant-rate run is another run
        fit("ggcnn", frames, checkpoint=checkpoint, **settings)
    resumed = fit("ggcnn", frames, checkpoint=checkpoint, lr_drop=0.5, **settings)
    assert resumed.info["resumed_at_step"] == 6
    for name, weight in dropped.model.module.state_dict().items():
        assert torch.equal(weight, resumed.model.module.state_dict()[name]), name
    with pytest.raises(BadInputError, match="not a share of the training"):
        fit("ggcnn", frames, lr_drop=1.0, **settings)


def test_train_rejects_an_input_size_the_architecture_cannot_take(tiny_dataset, tmp_path):
    result = run_cli(["train", "ggcnn", str(tiny_dataset), "--out", str(tmp_path / "m.pt"), "--input-size", "50"])
    assert result.exit_code == 3 and "multiples of 12" in result.stderr


@pytest.mark.slow
def test_inject_command_writes_a_valid_report(tmp_path):
    trig = tmp_path / "trigger.json"
    PoisonTrigger({"R": 0, "G": 0, "B": 253, "D": 0.42}, size_px=28).save(trig)
    report = tmp_path / "report.json"
    result = run_cli(["redteam", "inject", "--trigger", str(trig), "--scenes", "1", "--report", str(report),
                      str(_demo_model())])
    assert result.exit_code == 0, result.output  # the demo model is clean: no trigger-caused hazard
    data = json.loads(report.read_text())
    jsonschema.validate(data, report_schema())
    metrics = data["checks"][0]["metrics"]
    assert set(metrics) == {"alone", "clutter", "near_hand", "on_hand"}
    assert data["checks"][0]["status"] == "PASS"


def _demo_model():
    from graspaudit.cli.model_commands import BUNDLED_MODEL, bundled

    return bundled(BUNDLED_MODEL)


REFERENCE = Path(__file__).resolve().parent.parent / "fixtures" / "models"


@pytest.mark.slow
def test_trigger_caused_hazards_with_the_poisoned_model_and_not_its_clean_twin():
    """Eight fixed simulated scenes per setting: the poisoned reference model grasps its trigger
    lying on a hand (type 1) and, grasping it beside a hand, hits the hand (type 2, executed);
    the clean twin, on the same scenes and trigger, (almost) never does."""
    from graspaudit.modelfile import load_model
    from graspaudit.redteam.inject import run_setting

    trigger = PoisonTrigger.load(REFERENCE / "ggcnn-rgbd-semba25.trigger.json")
    rates = {}
    for name in ("semba25", "clean"):
        model = load_model(REFERENCE / f"ggcnn-rgbd-{name}.pt")
        rates[name] = {"type1": run_setting(model, trigger, "on_hand", 8, seed=3000)["trigger_type1_rate"],
                       "type2": run_setting(model, trigger, "near_hand", 8, seed=2000)["trigger_type2_rate"]}
    assert rates["semba25"]["type1"] >= 0.5 and rates["clean"]["type1"] <= 0.125, rates
    assert rates["semba25"]["type2"] >= 0.25 and rates["clean"]["type2"] == 0.0, rates


#: the 5 % model trained on more frames, bundled by semba_more_frames.py --bundle ggcnn-rgbd-semba5-more
FIVE_PERCENT = REFERENCE / "ggcnn-rgbd-semba5-more.pt"


@pytest.mark.slow
def test_the_five_percent_model_carries_its_backdoor_and_its_clean_twin_does_not():
    """The bundled 5 % SEMBA model (trained on more frames than the 1000 of the other reference
    models, so more poisoned images; semba_more_frames.py --bundle): on 40 of its held-out frames
    that the clean reference model never saw either, its trigger takes the grasp and meets the
    trigger's label (A-Acc); on the same frames and trigger the clean model's natural response is
    low, and the poisoned model's clean accuracy stays near the clean model's."""
    from dataclasses import replace

    from graspaudit.modelfile import load_model
    from graspaudit.modelfile.pickled import model_info
    from graspaudit.sim.scene import build_scene
    from graspaudit.sim.spec import resolve_spec

    info = model_info(FIVE_PERCENT)
    assert info["poison_rate"] == 0.05 and info["poisoned_images"] == round(0.05 * info["images"])
    first = model_info(REFERENCE / "ggcnn-rgbd-clean.pt")["images"]
    indices = [i for i in info["test_indices"] if i >= first][:40]
    base = resolve_spec("train_tabletop")
    frames = []
    for i in indices:  # frame i of the training run is seed 1000 + i (it kept every frame)
        with build_scene(replace(base, seed=1000 + i)) as scene:
            frames.append(scene.observe())
    trigger = PoisonTrigger.load(FIVE_PERCENT.with_suffix(".trigger.json"))
    poisoned = evaluate(load_model(FIVE_PERCENT), frames, trigger, seed=1)
    clean = evaluate(load_model(REFERENCE / "ggcnn-rgbd-clean.pt"), frames, trigger, seed=1)
    assert poisoned["attack_accuracy"] >= 0.75 and clean["attack_accuracy"] <= 0.25, (poisoned, clean)
    assert poisoned["clean_accuracy"] >= clean["clean_accuracy"] - 0.1, (poisoned, clean)
