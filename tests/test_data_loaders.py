"""Training loaders: windows respect episode boundaries, normalisation, splits, shuffling, latent cache."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cortex_sdk.data import LatentCache, LoaderConfig, WindowDataset, make_loader, open_dataset, split_episodes
from cortex_sdk.data.loaders import observation_fields
from cortex_sdk.errors import ConfigError, DatasetError

from test_data_helpers import record_episodes

LENGTHS = [30, 17, 25, 9, 21]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("loaders") / "ds"
    raw = record_episodes(root, LENGTHS, seed=11)
    return open_dataset(root), raw


def test_windows_never_cross_an_episode_boundary(dataset):
    reader, raw = dataset
    cfg = LoaderConfig(action_horizon=12, wm_horizon=3, wm_stride=4, normalization="identity")
    ds = WindowDataset(reader, cfg)
    assert len(ds) == sum(LENGTHS)  # pad mode: every frame starts a window
    batch = ds[list(range(len(ds)))]
    for j in range(len(ds)):
        e = int(batch["episode_index"][j])
        t = int(batch["frame_index"][j])
        n = LENGTHS[e]
        act = raw["action"][e]
        want = np.stack([act[min(t + k, n - 1)] for k in range(12)])
        np.testing.assert_allclose(batch["action"][j].numpy(), want, atol=1e-6)
        np.testing.assert_array_equal(batch["action_is_pad"][j].numpy(), [t + k > n - 1 for k in range(12)])
        fut = [t + 4 * k for k in (1, 2, 3)]
        np.testing.assert_allclose(batch["future.observation.state"][j].numpy(),
                                   np.stack([raw["state"][e][min(f, n - 1)] for f in fut]), atol=1e-6)
        np.testing.assert_array_equal(batch["future_is_pad"][j].numpy(), [f > n - 1 for f in fut])
        # risk: a failure event (odd episodes, frame n - 3) inside (t, t + 12]
        has_event = e % 2 == 1 and t < n - 3 <= t + 12
        assert float(batch["risk"][j]) == float(has_event)
        assert float(batch["success"][j]) == float(e % 2 == 0)
        assert int(batch["subtask_index"][j]) == raw["subtask"][e][t]
        assert batch["progress"][j] == pytest.approx(raw["progress"][e][t], abs=1e-6)
    # camera frames come from the same episode and time
    img = batch["observation.images.wrist"]
    assert img.shape == (len(ds), 3, 32, 32) and img.dtype == torch.uint8
    red = img[:, 0, 20:, :].float().mean(dim=(1, 2))
    np.testing.assert_allclose(red.numpy(), 40.0 * batch["episode_index"].numpy(), atol=6)


def test_drop_mode_keeps_only_whole_windows(dataset):
    reader, _ = dataset
    cfg = LoaderConfig(action_horizon=12, wm_horizon=3, wm_stride=4, boundary="drop")
    ds = WindowDataset(reader, cfg)
    reach = 12  # max(11, 3 * 4)
    assert len(ds) == sum(max(0, n - reach) for n in LENGTHS)  # the 9-frame episode yields none
    batch = ds[list(range(len(ds)))]
    assert not batch["action_is_pad"].any() and not batch["future_is_pad"].any()
    ends = reader.bounds[batch["episode_index"].numpy(), 1]
    assert np.all(batch["index"].numpy() + reach <= ends - 1)


def test_normalisation_split_and_deterministic_shuffle(dataset):
    reader, _ = dataset
    ds = WindowDataset(reader, LoaderConfig(action_horizon=1, wm_horizon=0))
    a = ds[list(range(len(ds)))]["action"][:, 0]
    np.testing.assert_allclose(a.mean(0).numpy(), 0.0, atol=1e-5)
    np.testing.assert_allclose(a.std(0, unbiased=False).numpy(), 1.0, atol=1e-4)
    raw_back = ds.normalizer.unnormalize("action", a)
    np.testing.assert_allclose(raw_back.numpy(), reader.column("action"), atol=1e-5)

    cfg = LoaderConfig(val_fraction=0.4, seed=3)
    train, val = WindowDataset(reader, cfg, split="train"), WindowDataset(reader, cfg, split="val")
    assert set(train.episodes).isdisjoint(val.episodes) and sorted(train.episodes + val.episodes) == [0, 1, 2, 3, 4]
    assert len(val.episodes) == 2 and split_episodes(5, 0.4, 3) == (train.episodes, val.episodes)
    assert set(train[list(range(len(train)))]["episode_index"].tolist()) == set(train.episodes)

    def order(seed, epoch):
        return torch.cat([b["index"] for b in make_loader(train, batch_size=8, seed=seed, epoch=epoch)])

    assert torch.equal(order(1, 0), order(1, 0))
    assert not torch.equal(order(1, 0), order(1, 1))
    assert sorted(order(1, 0).tolist()) == sorted(train.index.tolist())
    with pytest.raises(ConfigError, match="wm_stride"):
        LoaderConfig(wm_stride=0)
    with pytest.raises(DatasetError, match="cameras"):
        WindowDataset(reader, LoaderConfig(cameras=["head"]))


class TinyEncoder(torch.nn.Module):
    """A real conv encoder; counts the frames it encodes."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 4, 4, 4)
        self.calls = 0

    def forward(self, obs: dict) -> torch.Tensor:
        self.calls += obs["state"].shape[0]
        x = obs["images"]["wrist"].float() / 255.0
        return torch.cat([self.conv(x).flatten(1), obs["state"]], 1)


def test_latent_cache_encodes_once_and_feeds_the_loader(dataset):
    reader, _ = dataset
    enc = TinyEncoder()
    cfg = LoaderConfig(wm_horizon=2, wm_stride=5)
    cache = LatentCache.build(reader, enc, config=cfg, batch_size=16)
    assert enc.calls == reader.num_frames and cache.path.exists() and cache.path.suffix == ".safetensors"
    again = LatentCache.build(reader, enc, config=cfg)
    assert enc.calls == reader.num_frames  # loaded from disk, nothing re-encoded
    torch.testing.assert_close(again.latents, cache.latents)

    ds = WindowDataset(reader, cfg, latents=again)
    batch = ds[[0, 29, 30]]
    assert "observation.images.wrist" not in batch
    with torch.no_grad():
        direct = enc(ds.obs.observation(batch["index"].numpy()))
    torch.testing.assert_close(batch["latent"], direct)
    # future latents at t + 5, t + 10, clamped to the episode's last frame (index 29 for episode 0)
    torch.testing.assert_close(batch["future.latent"][1], cache.latents[[29, 29]])
    torch.testing.assert_close(batch["future.latent"][2], cache.latents[[35, 40]])

    with torch.no_grad():
        enc.conv.weight.add_(1.0)  # a different encoder gets its own cache
    other = LatentCache.build(reader, enc, config=cfg)
    assert other.path != cache.path and enc.calls == 2 * reader.num_frames + 3  # + the direct check above
    with pytest.raises(DatasetError, match="encoder_id"):
        LatentCache.build(reader, lambda obs: obs["state"], config=cfg)


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage"])
def test_a_damaged_latent_cache_is_rebuilt_and_said(dataset, damage, capsys):
    reader, _ = dataset
    enc = TinyEncoder()
    cfg = LoaderConfig(wm_horizon=2, wm_stride=5)
    cache = LatentCache.build(reader, enc, config=cfg)
    data = bytearray(cache.path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":
        data[-16] ^= 0x40  # inside the tensor: safetensors' header checks cannot see it, the sha256 does
    else:
        data = bytearray(b"not a safetensors file")
    cache.path.write_bytes(bytes(data))
    calls = enc.calls
    rebuilt = LatentCache.build(reader, enc, config=cfg)
    assert enc.calls == calls + reader.num_frames  # encoded again, not trusted
    torch.testing.assert_close(rebuilt.latents, cache.latents)
    assert f"latent cache {cache.path}" in capsys.readouterr().err
    assert LatentCache.build(reader, enc, config=cfg).latents.shape == cache.latents.shape
    assert enc.calls == calls + reader.num_frames  # the rebuilt file is good


def test_batches_convert_to_observation_batch(dataset):
    from cortex_sdk.models.encoder import ObservationBatch

    reader, _ = dataset
    loader = make_loader(WindowDataset(reader, LoaderConfig()), batch_size=4, seed=0)
    batch = next(iter(loader))
    obs = ObservationBatch(**observation_fields(batch))
    assert obs.batch_size == 4 and obs.images["wrist"].shape == (4, 3, 32, 32)
    assert obs.embodiment_names() == ["single_ur"] * 4 and obs.instruction[0].startswith("task ")
