import json

import pytest
import torch
import torch.nn.functional as F

from wpe.model.codecs import CodecError, ConvAutoencoder, DiffusersVAE, IdentityCodec, frames_to_unit, load_codec

from ._helpers import tiny_autoencoder_kl


def random_frames(b=2, t=3, h=16, w=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, t, h, w, 3), generator=g, dtype=torch.uint8)


def smooth_frames(n=8, size=32, seed=0):
    """Blurry random images: learnable structure, unlike white noise."""
    g = torch.Generator().manual_seed(seed)
    small = torch.rand(n, 3, size // 8, size // 8, generator=g)
    x = F.interpolate(small, size=(size, size), mode="bilinear", align_corners=False)
    return (x * 255).round().to(torch.uint8).permute(0, 2, 3, 1).unsqueeze(0)  # (1, n, H, W, 3)


def test_identity_is_exact(tmp_path):
    codec = IdentityCodec()
    frames = random_frames()
    z = codec.encode(frames)
    assert z.shape == (2, 3, 3, 16, 16) and z.min() >= -1 and z.max() <= 1
    assert torch.equal(codec.decode(z), frames)
    assert codec.latent_shape(64, 48) == (3, 64, 48)
    codec.save(tmp_path)
    assert isinstance(load_codec(tmp_path), IdentityCodec)


@pytest.mark.parametrize("downsample,channels", [(4, 8), (8, 16)])
def test_conv_autoencoder_shapes(downsample, channels):
    codec = ConvAutoencoder(downsample=downsample, latent_channels=channels, base_channels=8).eval()
    frames = random_frames(h=32, w=32)
    z = codec.encode(frames)
    assert z.shape == (2, 3, *codec.latent_shape(32, 32)) == (2, 3, channels, 32 // downsample, 32 // downsample)
    out = codec.decode(z)
    assert out.shape == frames.shape and out.dtype == torch.uint8
    with pytest.raises(ValueError, match="not divisible"):
        codec.latent_shape(30, 32)


def test_conv_autoencoder_trains_and_round_trips_through_disk(tmp_path):
    torch.manual_seed(0)
    codec = ConvAutoencoder(downsample=4, latent_channels=8, base_channels=8)
    frames = smooth_frames(size=16)
    x = frames_to_unit(frames[0])
    opt = torch.optim.AdamW(codec.parameters(), lr=2e-3)
    losses = []
    for _ in range(20):
        loss = F.mse_loss(codec(x), x)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 2, losses

    codec.eval()
    scale = codec.fit_latent_scale(frames)
    assert scale > 0
    assert codec.encode(frames).std().item() == pytest.approx(1.0, rel=1e-4)

    codec.save(tmp_path)
    meta = json.loads((tmp_path / "codec.json").read_text())
    assert meta == {"type": "conv_autoencoder", "config": {"downsample": 4, "latent_channels": 8, "base_channels": 8}}
    loaded = load_codec(tmp_path)
    assert isinstance(loaded, ConvAutoencoder)
    torch.testing.assert_close(loaded.encode(frames), codec.encode(frames), rtol=0, atol=0)
    assert torch.equal(loaded.decode(codec.encode(frames)), codec.decode(codec.encode(frames)))


def test_unknown_codec_type(tmp_path):
    (tmp_path / "codec.json").write_text('{"type": "jpeg"}')
    with pytest.raises(ValueError, match="unknown codec type"):
        load_codec(tmp_path)


def test_diffusers_vae_save_and_load(tmp_path):
    vae = tiny_autoencoder_kl()
    vae.save_pretrained(str(tmp_path / "raw"), safe_serialization=True)
    codec = DiffusersVAE.from_pretrained(tmp_path / "raw")
    assert (codec.downsample, codec.channels) == (2, 4)
    assert (codec.scaling_factor, codec.shift_factor) == (1.5305, 0.0609)

    frames = random_frames(h=16, w=16)
    z = codec.encode(frames)
    assert z.shape == (2, 3, *codec.latent_shape(16, 16)) == (2, 3, 4, 8, 8)
    with torch.no_grad():
        mean = vae.encode(frames_to_unit(frames.flatten(0, 1))).latent_dist.mean
    torch.testing.assert_close(z.flatten(0, 1), (mean - 0.0609) * 1.5305)
    out = codec.decode(z)
    assert out.shape == frames.shape and out.dtype == torch.uint8

    codec.save(tmp_path / "codec")
    loaded = load_codec(tmp_path / "codec")
    assert isinstance(loaded, DiffusersVAE)
    torch.testing.assert_close(loaded.encode(frames), z)


def test_diffusers_vae_refuses_pickled_weights(tmp_path):
    tiny_autoencoder_kl().save_pretrained(str(tmp_path), safe_serialization=False)
    assert not list(tmp_path.glob("*.safetensors"))
    with pytest.raises(
        CodecError, match="not a diffusers AutoencoderKL.*no file named diffusion_pytorch_model.safetensors"
    ):
        DiffusersVAE.from_pretrained(tmp_path)


def test_diffusers_vae_without_the_shift_scales_only_and_keeps_that_when_saved(tmp_path):
    vae = tiny_autoencoder_kl()
    vae.save_pretrained(str(tmp_path / "raw"), safe_serialization=True)
    codec = DiffusersVAE.from_pretrained(tmp_path / "raw", shift=False)
    frames = random_frames(h=16, w=16)
    with torch.no_grad():
        mean = vae.encode(frames_to_unit(frames.flatten(0, 1))).latent_dist.mean
    z = codec.encode(frames)
    torch.testing.assert_close(z.flatten(0, 1), mean * 1.5305)  # WorldGym's vae.py: no shift
    codec.save(tmp_path / "codec")
    loaded = load_codec(tmp_path / "codec")
    assert loaded.shift is False
    torch.testing.assert_close(loaded.encode(frames), z)
    torch.testing.assert_close(loaded.decode(z), codec.decode(z))
