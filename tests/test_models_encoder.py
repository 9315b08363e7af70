"""Encoder, tokenizer, backbone hook, checkpoints and the `cortex model info` verb."""

from __future__ import annotations

import json
import zlib

import pytest
import torch
from safetensors.torch import load_file, save_file

from cortex_cli.main import main as cortex
from cortex_sdk.errors import CheckpointMismatchError, ConfigError, ModelError
from cortex_sdk.models import CortexModel, ObservationBatch, load_backbone, preset, save_backbone, tokenize
from models_helpers import observations, tiny_model


def test_tokenizer_is_stable_and_order_aware() -> None:
    ids = tokenize(["Pick the cube!", "cube the pick"], vocab=1024, max_tokens=8)
    assert ids.shape == (2, 8) and ids.dtype == torch.long
    assert ids[0, 0].item() == 1 + zlib.crc32(b"pick") % 1023  # same id on every machine and process
    assert ids[0, 3].item() == 1 + zlib.crc32(b"pick the") % 1023  # bigrams carry word order
    assert set(ids[0, :3].tolist()) == set(ids[1, :3].tolist()) and not torch.equal(ids[0], ids[1])
    assert ids[0, 5:].eq(0).all()  # 3 words + 2 bigrams, then padding
    with pytest.raises(ModelError, match="sequence of strings"):
        tokenize("pick", 1024, 8)


def test_encoder_latent_is_normalised_and_camera_subsets_work() -> None:
    model = tiny_model()
    for cams in (("scene",), ("scene", "wrist_left", "wrist_right")):
        z, l = model.encode(observations(model, cameras=cams))
        assert z.shape == (2, model.config.latent_dim) and l.shape == (2, model.config.text_dim)
        assert torch.allclose(z.mean(-1), torch.zeros(2), atol=1e-5)
        assert torch.allclose(z.var(-1, unbiased=False), torch.ones(2), atol=1e-3)


def test_uint8_and_float_images_agree_and_force_is_optional() -> None:
    model = tiny_model()
    obs = observations(model)
    as_float = ObservationBatch({k: v.float() / 255 for k, v in obs.images.items()}, obs.state, obs.embodiment,
                                obs.instruction, obs.force)
    z_u8, _ = model.encode(obs)
    z_f, _ = model.encode(as_float)
    assert torch.allclose(z_u8, z_f, atol=1e-5)
    no_force = ObservationBatch(obs.images, obs.state, obs.embodiment, obs.instruction, None)
    z_nf, _ = model.encode(no_force)
    assert not torch.allclose(z_nf, z_u8)


def test_mixed_embodiment_batch_equals_separate_batches() -> None:
    model = tiny_model()
    obs = observations(model, batch=3)
    mixed = ObservationBatch(obs.images, obs.state, ["dual_ur", "single_ur", "dual_ur"], obs.instruction, obs.force)
    z_mixed, _ = model.encode(mixed)
    z_single, _ = model.encode(ObservationBatch(*[getattr(obs.select(1), f) for f in ("images", "state")],
                                                "single_ur", obs.select(1).instruction, obs.select(1).force))
    z_dual, _ = model.encode(obs)
    assert torch.allclose(z_mixed[1], z_single[0], atol=1e-5)
    assert torch.allclose(z_mixed[[0, 2]], z_dual[[0, 2]], atol=1e-5)
    # The per-embodiment state adapter makes the embodiment matter.
    assert not torch.allclose(z_mixed[1], z_dual[1], atol=1e-3)


def test_bad_observations_fail_with_the_fix_in_the_message() -> None:
    model = tiny_model()
    obs = observations(model)
    wide = ObservationBatch(obs.images, torch.zeros(2, model.config.state_dim + 1), "dual_ur", obs.instruction)
    with pytest.raises(ModelError, match="state_dim"):
        model.encode(wide)
    small = ObservationBatch({"scene": torch.zeros(2, 3, 8, 8)}, obs.state, "dual_ur", obs.instruction)
    with pytest.raises(ModelError, match="image_size"):
        model.encode(small)
    with pytest.raises(ModelError, match="object_state"):
        model.encode(ObservationBatch(obs.images, obs.state, "dual_ur", obs.instruction, object_state=torch.zeros(2, 3)))
    with pytest.raises(ConfigError, match="arms"):
        preset("tiny", embodiments={"tri_arm": 3})
    with pytest.raises(ConfigError, match="unknown model preset"):
        preset("huge")


def test_state_observation_mode_without_images() -> None:
    model = tiny_model(object_state_dim=9)
    obs = ObservationBatch({}, torch.randn(2, 6), "single_ur", ["pick", "place"], object_state=torch.randn(2, 7))
    z, _ = model.encode(obs)
    assert z.shape == (2, model.config.latent_dim) and torch.isfinite(z).all()
    with pytest.raises(ModelError, match="object_state"):
        model.encode(ObservationBatch({}, torch.randn(2, 6), "single_ur", ["pick", "place"]))


def test_a_model_without_joint_velocity_never_reads_them() -> None:
    """``joint_velocity = False``: states that differ only in the velocity entries give the same latent and the
    same direct observation; a position change still moves both; an embodiment without recorded entries is refused."""
    model = tiny_model(object_state_dim=9, joint_velocity=False, velocity_entries={"single_ur": [2, 3]})
    model.eval()
    env = torch.randn(2, 7)
    state = torch.randn(2, 6)
    moved_velocity, moved_position = state.clone(), state.clone()
    moved_velocity[:, 2:4] += 5.0
    moved_position[:, 0] += 1.0

    def read(s):
        obs = ObservationBatch({}, s, "single_ur", ["pick", "place"], object_state=env)
        return model.encode(obs)[0], model.encoder.direct_observation(obs)

    (z, direct), (z_v, direct_v), (z_p, direct_p) = read(state), read(moved_velocity), read(moved_position)
    assert torch.equal(z, z_v) and torch.equal(direct, direct_v)
    assert not torch.allclose(z, z_p) and not torch.allclose(direct, direct_p)
    assert torch.all(direct[:, 2:4] == 0)
    with pytest.raises(ModelError, match="joint velocities.*dual_ur"):
        model.encode(ObservationBatch({}, state, "dual_ur", ["pick", "place"], object_state=env))
    reading = tiny_model(object_state_dim=9)  # the default reads them
    obs = ObservationBatch({}, state, "single_ur", ["pick", "place"], object_state=env)
    assert not torch.allclose(reading.encoder.direct_observation(obs),
                              reading.encoder.direct_observation(ObservationBatch({}, moved_velocity, "single_ur",
                                                                                  ["pick", "place"], object_state=env)))


def test_relative_object_features_are_the_hand_to_object_offset_in_metres() -> None:
    """``relative_object``: the direct observation ends with ``d / sqrt(d^2 + s^2)`` of the object's position minus
    the hand's, both un-normalised with the recorded statistics; it moves with the item by the millimetre, is 0
    with the hand over the item, zero for a missing arm, and an embodiment without recorded hands is refused."""
    from cortex_sdk.models.config import RELATIVE_SCALE_M

    entries = {"objects": {"index": [[0, 1, 2]], "shift": [[0.5, 0.1, 0.07]], "scale": [[0.02, 0.05, 0.05]]},
               "single_ur": {"index": [[3, 4, 5]], "shift": [[0.5, 0.07, 0.13]], "scale": [[0.02, 0.05, 0.05]]}}
    model = tiny_model(object_state_dim=9, relative_object=True, relative_entries=entries)
    c = model.config
    assert c.relative_dim == 3 * max(c.embodiments.values()) and c.direct_dim == c.state_dim + 9 + c.relative_dim
    hand = torch.tensor([0.52, 0.09, 0.20])
    item = torch.tensor([0.52 + 0.003, 0.09, 0.20 - 0.01])  # 3 mm along x, 1 cm below the hand

    def direct(hand_xyz, item_xyz):
        state = torch.zeros(1, 6)
        state[0, 3:6] = (hand_xyz - torch.tensor([0.5, 0.07, 0.13])) / torch.tensor([0.02, 0.05, 0.05])
        env = torch.zeros(1, 9)
        env[0, :3] = (item_xyz - torch.tensor([0.5, 0.1, 0.07])) / torch.tensor([0.02, 0.05, 0.05])
        return model.encoder.direct_observation(ObservationBatch({}, state, "single_ur", ["pick"], object_state=env))

    u = direct(hand, item)[0, -c.relative_dim:]
    delta = item - hand
    torch.testing.assert_close(u[:3], delta / torch.sqrt(delta ** 2 + RELATIVE_SCALE_M ** 2), atol=1e-5, rtol=1e-4)
    assert torch.all(u[3:] == 0)  # single_ur has one arm: the second slot stays empty
    torch.testing.assert_close(direct(hand, hand)[0, -c.relative_dim:], torch.zeros(c.relative_dim), atol=1e-5, rtol=0)
    moved = direct(hand, item + torch.tensor([0.001, 0.0, 0.0]))[0, -c.relative_dim:]
    assert 0.04 < float(moved[0] - u[0]) < 0.05  # a millimetre near the item is about 0.05 units
    with pytest.raises(ModelError, match="hand-to-object.*dual_ur"):
        model.encoder.direct_observation(ObservationBatch({}, torch.zeros(1, 6), "dual_ur", ["pick"],
                                                          object_state=torch.zeros(1, 9)))
    with pytest.raises(ModelError, match="relative_entries records no object"):
        tiny_model(object_state_dim=9, relative_object=True)


@pytest.mark.parametrize("features,kind", [("flatten", "cortex_vision"), ("keypoints", "cortex_keypoints")])
def test_text_and_vision_backbones_load_from_a_local_directory(tmp_path, features, kind) -> None:
    source = tiny_model(seed=3, vision_features=features)
    c = source.config
    save_backbone(source.text, tmp_path / "text", "cortex_text",
                  {"vocab": c.text_vocab, "dim": c.text_dim, "max_tokens": c.text_max_tokens, "hidden_dim": c.hidden_dim})
    save_backbone(source.encoder.vision, tmp_path / "vision", kind,
                  {"image_size": c.image_size, "channels": c.conv_channels, "dim": c.hidden_dim,
                   "keypoints": c.keypoints})
    seeded = tiny_model(seed=4, text_backbone_dir=str(tmp_path / "text"), vision_backbone_dir=str(tmp_path / "vision"))
    prompts = ["pick up the red cube", "sort the trash"]
    assert torch.allclose(seeded.embed_instruction(prompts), source.embed_instruction(prompts))
    images = torch.rand(2, 3, c.image_size, c.image_size)
    assert torch.allclose(seeded.encoder.vision(images), source.encoder.vision(images))
    with pytest.raises(CheckpointMismatchError, match="kind"):
        load_backbone(tmp_path / "text", expected_kinds=("cortex_vision", "cortex_keypoints"))


def test_model_weights_round_trip_through_safetensors(tmp_path) -> None:
    model = tiny_model(seed=5)
    path = tmp_path / "model.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path))
    other = CortexModel(preset("tiny"))
    other.load_state_dict(load_file(str(path)), strict=True)
    obs = observations(model)
    assert torch.equal(model.encode(obs)[0], other.encode(obs)[0])


def test_cli_model_info_reports_parameter_counts(capsys) -> None:
    assert cortex(["model", "info", "--preset", "tiny", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    counts = report["parameters"]
    assert counts["total"] == sum(p.numel() for p in CortexModel(preset("tiny")).parameters())
    assert counts["total"] == sum(v for k, v in counts.items() if k not in ("total", "policy_adapters_per_embodiment"))
    assert report["settings"]["wm_stride"] == 12
    assert cortex(["model", "info", "--preset", "tiny", "--set", "latent_dim=-1"]) == 2
    assert "latent_dim" in capsys.readouterr().err
