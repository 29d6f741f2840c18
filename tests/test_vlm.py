"""The VLM reward model on the CPU: the reward formula against open_clip's own encoders, the fused forward
against open_clip's and peft's module forward, LoRA (count, frozen weights, a CAL step, save/load), bad input."""

import json

import pytest
import torch
import torch.nn.functional as F

from saft_warp.saft import losses
from saft_warp.vlm import (
    FastPathConfig,
    LoraSettings,
    WeightsNotFoundError,
    load_backbone,
    load_reward_model,
)
from saft_warp.vlm.backbones import tiny_random_config

GOAL = "pole vertically upright on top of the cart"
BASELINE = "pole and cart"


def smooth_images(n, size=32, seed=0):
    """Normalised-looking images with structure (low-frequency noise), so rewards differ between them."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.randn(n, 3, 4, 4, generator=g)
    return F.interpolate(coarse, size=(size, size), mode="bilinear", align_corners=False)


def perturb_adapters(rm, scale=0.05, seed=1):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in rm.trainable_parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)


def tiny(**kw):
    kw.setdefault("goal", GOAL)
    return load_reward_model("tiny-random", device="cpu", **kw)


# -- the reward --------------------------------------------------------------------------------------------------


def test_reward_is_cosine_to_goal_embedding():
    rm = tiny()
    reference = load_backbone("tiny-random", seed=0).model  # same seed: the same untouched open_clip model
    x = smooth_images(6)
    with torch.no_grad():
        image = reference.encode_image(x)
        text = reference.encode_text(reference_tokens(rm, [GOAL]))
    expected = F.cosine_similarity(image, text, dim=-1)
    r = rm.reward(x)
    assert r.shape == (6,) and r.dtype == torch.float32
    torch.testing.assert_close(r, expected, atol=1e-5, rtol=0)
    assert r.std() > 1e-4  # the images are told apart


def reference_tokens(rm, prompts):
    return rm.backbone.tokenizer(prompts)


def test_goal_baseline_regularisation_matches_formula():
    goals = [GOAL, "the pole stands straight up"]
    baselines = [BASELINE, "a cart"]
    alpha = 0.5
    rm = tiny(goal=goals, baseline=baselines, alpha=alpha)
    reference = load_backbone("tiny-random", seed=0).model
    x = smooth_images(5, seed=3)
    with torch.no_grad():
        xi = F.normalize(reference.encode_image(x), dim=-1)
        g = F.normalize(reference.encode_text(reference_tokens(rm, goals)), dim=-1).mean(0)
        b = F.normalize(reference.encode_text(reference_tokens(rm, baselines)), dim=-1).mean(0)
    d = g - b
    P = alpha * torch.outer(d, d) / d.dot(d) + (1 - alpha) * torch.eye(d.shape[0])
    expected = 1 - 0.5 * ((xi - g) @ P).square().sum(-1)
    torch.testing.assert_close(rm.reward(x), expected, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="baseline"):
        tiny(alpha=0.5)  # regularisation needs baseline prompts


def test_fused_forward_matches_open_clip_and_peft_modules():
    rm = tiny(lora=LoraSettings(dropout=0.0))
    perturb_adapters(rm)
    x = smooth_images(4)
    # no-grad path: adapters merged into the weights vs peft's unmerged module forward
    torch.testing.assert_close(rm.reward(x), rm.reference_reward(x), atol=1e-5, rtol=0)
    # training path (the last block for the class token only) and its gradients
    fused = rm.reward_train(x)
    module = rm.reference_reward(x, train=True)
    torch.testing.assert_close(fused, module, atol=1e-5, rtol=0)
    g_fused = torch.autograd.grad(fused.sum(), rm.trainable_parameters())
    g_module = torch.autograd.grad(module.sum(), rm.trainable_parameters())
    for a, b in zip(g_fused, g_module):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
    assert rm.fused_reason is None


def test_fused_lora_layer_applies_dropout_as_peft_does():
    from saft_warp.vlm.tower import _Linear

    rm = tiny(lora=LoraSettings(dropout=0.3))
    perturb_adapters(rm)
    layer = rm.visual.transformer.resblocks[0].mlp.c_fc  # a peft LoRA linear
    layer.train()
    x = torch.randn(2, 5, layer.in_features)
    torch.manual_seed(4)
    expected = layer(x)  # peft: base(x) + B(A(dropout(x))) * alpha / r
    torch.manual_seed(4)
    got = _Linear(layer, None, fp8=False).train(x)
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=1e-5)
    torch.manual_seed(5)
    assert not torch.allclose(_Linear(layer, None, fp8=False).train(x), expected)  # the masks are random
    layer.eval()


def test_reward_follows_adapter_updates_and_is_deterministic():
    a, b = tiny(), tiny()
    x = smooth_images(3)
    assert torch.equal(a.reward(x), b.reward(x))  # same seed, same model
    before = a.reward(x)
    perturb_adapters(a)  # in-place edit: the merged weights must be refreshed
    assert not torch.allclose(a.reward(x), before)
    torch.testing.assert_close(a.reward(x), a.reference_reward(x), atol=1e-5, rtol=0)
    other = load_reward_model("tiny-random", goal=GOAL, seed=1)
    assert not torch.allclose(other.reward(x), before)


def test_bfloat16_and_float8_paths_track_float32():
    x = smooth_images(8, seed=5)
    r32 = tiny().reward(x)
    r16 = tiny(dtype=torch.bfloat16).reward(x)
    r8 = tiny(fast=FastPathConfig(fp8=True)).reward(x)
    spread = float(r32.max() - r32.min())
    # bfloat16 keeps 8 significant bits, float8 e4m3 4: errors well inside the spread of the rewards
    assert (r16 - r32).abs().max() < 0.1 * spread
    assert (r8 - r32).abs().max() < 0.3 * spread
    assert torch.corrcoef(torch.stack([r32, r16]))[0, 1] > 0.99


# -- LoRA ----------------------------------------------------------------------------------------------------------


def test_lora_on_vit_b16_has_184320_parameters_on_the_mlps_of_the_image_tower_only():
    rm = load_reward_model("ViT-B-16", pretrained="random", goal=GOAL)
    assert rm.image_size == (224, 224)
    trainable = rm.trainable_parameters()
    assert sum(p.numel() for p in trainable) == 12 * 2 * 2 * (768 + 3072) == 184_320
    adapted = [n for n, m in rm.clip.named_modules() if hasattr(m, "lora_A") and "default" in m.lora_A]
    assert len(adapted) == 24
    assert all(n.startswith("visual.") and n.endswith(("mlp.c_fc", "mlp.c_proj")) for n in adapted)
    trainable_ids = {id(p) for p in trainable}
    named = dict(rm.clip.named_parameters())
    assert all(p.requires_grad == (id(p) in trainable_ids) for p in named.values())
    assert all("lora_" in n and n.startswith("visual.") for n, p in named.items() if p.requires_grad)
    assert not any("out_proj" in n and "lora" in n for n in named)
    opt = rm.new_optimizer()
    assert isinstance(opt, torch.optim.Adam) and opt.param_groups[0]["lr"] == 1e-6
    assert rm.new_optimizer(1e-4) is not opt and rm.new_optimizer(1e-4).param_groups[0]["lr"] == 1e-4


def test_optimizer_step_changes_only_lora_parameters():
    rm = tiny(lora=LoraSettings(lr=1e-3))  # a large step, so that the rewards visibly move
    before = {n: p.detach().clone() for n, p in rm.clip.named_parameters()}
    x = smooth_images(4)
    r0 = rm.reward(x)  # merges the initial adapters into the no-grad path
    loss = rm.reward_train(x).mean()
    loss.backward()
    rm.new_optimizer().step()
    changed = {n for n, p in rm.clip.named_parameters() if not torch.equal(p.detach(), before[n])}
    assert changed, "the step changed nothing"
    assert all("lora_" in n for n in changed)
    for n, p in rm.clip.named_parameters():
        if "lora_" not in n:
            assert torch.equal(p.detach(), before[n]), n  # frozen weights bit-identical
    # the no-grad path picks the new adapters up (fused Adam leaves version counters alone: the step hook)
    r1 = rm.reward(x)
    assert (r1 - r0).abs().max() > 1e-4
    torch.testing.assert_close(r1, rm.reference_reward(x), atol=1e-5, rtol=0)


def test_one_cal_step_tightens_positives_and_spreads_negatives():
    # lr 1e-3 instead of the paper's 1e-6 so that one step moves the tiny random model measurably
    rm = tiny(lora=LoraSettings(lr=1e-3))
    x = smooth_images(8, seed=11)
    pos, neg = x.flip(3), x.flip(2)  # CartPole's plan: horizontal flip positive, vertical flip negative

    def spreads(score):
        r = score(torch.cat([x, pos, neg]))
        ra, rp, rn = r[:8], r[8:16, None], r[16:, None]
        return torch.cat([ra[:, None], rp], 1).std(1).mean(), torch.cat([ra[:, None], rn], 1).std(1).mean()

    pos0, neg0 = spreads(rm.reward)
    torch.manual_seed(0)
    r = rm.reward_train(torch.cat([x, pos, neg]))
    loss = losses.cal_loss(r[:8], r[8:16, None], r[16:, None], beta=0.5)
    loss.backward()
    rm.new_optimizer().step()
    pos1, neg1 = spreads(rm.reward)
    assert pos1 < pos0
    assert neg1 > neg0


def test_adapter_save_load_round_trip(tmp_path):
    rm = tiny(lora=LoraSettings(lr=1e-3))
    x = smooth_images(5)
    rm.reward_train(x).sum().backward()
    rm.new_optimizer().step()
    rm.save_adapter(tmp_path / "adapter")
    assert (tmp_path / "adapter" / "adapter_model.safetensors").is_file()
    config = json.loads((tmp_path / "adapter" / "adapter_config.json").read_text())
    assert config["r"] == 2 and config["lora_alpha"] == 32 and config["lora_dropout"] == 0.1
    assert sorted(config["target_modules"]) == ["c_fc", "c_proj"]

    fresh = tiny(lora=LoraSettings(lr=1e-3))
    assert not torch.equal(fresh.reward(x), rm.reward(x))
    fresh.load_adapter(tmp_path / "adapter")
    assert torch.equal(fresh.reward(x), rm.reward(x))

    state = rm.state_dict()
    other = tiny(lora=LoraSettings(lr=1e-3))
    other.load_state_dict(state)
    assert torch.equal(other.reward(x), rm.reward(x))
    assert set(state) == {"backbone", "lora", "adapter"}  # optimisers belong to their updaters


def test_local_checkpoint_directory_loads_the_same_model(tmp_path):
    from safetensors.torch import save_file

    source = load_backbone("tiny-random", seed=3)
    directory = tmp_path / "ckpt"
    directory.mkdir()
    (directory / "open_clip_config.json").write_text(json.dumps({"model_cfg": tiny_random_config()}))
    weights = {k: v.contiguous() for k, v in source.model.state_dict().items()}
    save_file(weights, str(directory / "open_clip_model.safetensors"))
    from_dir = load_reward_model(str(directory), goal=GOAL)
    same = load_reward_model("tiny-random", goal=GOAL, seed=3)
    x = smooth_images(3)
    torch.testing.assert_close(from_dir.reward(x), same.reward(x), atol=1e-6, rtol=0)


# -- bad input -----------------------------------------------------------------------------------------------------


def test_mismatched_pixel_shapes_are_rejected():
    rm = tiny()
    with pytest.raises(ValueError, match=r"\(32, 32\)"):
        rm.reward(torch.zeros(2, 3, 64, 64))
    with pytest.raises(ValueError, match=r"\(V, 3, H, W\)"):
        rm.reward(torch.zeros(2, 4, 32, 32))
    with pytest.raises(ValueError, match=r"\(V, 3, H, W\)"):
        rm.reward_train(torch.zeros(3, 32, 32))
    with pytest.raises(TypeError, match="floating"):
        rm.reward(torch.zeros(2, 3, 32, 32, dtype=torch.uint8))
    with pytest.raises(TypeError, match="torch tensor"):
        rm.reward([[0.0]])
    with pytest.raises(ValueError, match="float32 tensor of shape"):
        rm.reward(torch.zeros(2, 3, 32, 32), out=torch.zeros(3))


def test_unknown_backbone_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown backbone 'ViT-B-61'.*ViT-B-16"):
        load_reward_model("ViT-B-61", goal=GOAL)
    with pytest.raises(ValueError, match="not a pretrained tag"):
        load_reward_model("ViT-B-16", pretrained="no-such-tag", goal=GOAL)


def test_missing_and_corrupt_checkpoints_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_reward_model("ViT-B-16", checkpoint=tmp_path / "nope.safetensors", goal=GOAL)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_reward_model(str(tmp_path / "missing" / "model.pt"), goal=GOAL)
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "open_clip_config.json").write_text(json.dumps({"model_cfg": tiny_random_config()}))
    (corrupt / "open_clip_model.safetensors").write_bytes(b"\x00not a safetensors file" * 10)
    with pytest.raises(ValueError, match="could not be loaded"):
        load_reward_model(str(corrupt), goal=GOAL)
    (corrupt / "open_clip_config.json").write_text("{not json")
    with pytest.raises(ValueError, match="open_clip_config.json"):
        load_reward_model(str(corrupt), goal=GOAL)


def test_weights_not_on_disk_name_both_ways_to_get_them(tmp_path):
    with pytest.raises(WeightsNotFoundError) as info:
        load_reward_model("ViT-B-16", goal=GOAL, cache_dir=tmp_path)  # laion2b_s34b_b88k, an empty cache
    message = str(info.value)
    assert "laion2b_s34b_b88k" in message and "not on disk" in message
    assert "download=True" in message and "checkpoint=" in message
    # SigLIP2's tokenizer comes from the Hugging Face Hub: no download, a clear error instead
    with pytest.raises(WeightsNotFoundError, match="tokenizer"):
        load_reward_model("siglip2", pretrained="random", goal=GOAL, cache_dir=tmp_path)


def test_adapter_mismatch_and_corrupt_adapter_are_clear_errors(tmp_path):
    tiny(lora=LoraSettings(rank=4)).save_adapter(tmp_path / "rank4")
    with pytest.raises(ValueError, match="r=4"):
        tiny().load_adapter(tmp_path / "rank4")
    (tmp_path / "rank4" / "adapter_model.safetensors").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt"):
        tiny(lora=LoraSettings(rank=4)).load_adapter(tmp_path / "rank4")
    with pytest.raises(FileNotFoundError):
        tiny().load_adapter(tmp_path / "nothing-here")


def test_cached_pretrained_weights_are_found_without_network(tmp_path):
    from saft_warp.vlm.backbones import cached_weights_file

    # Hugging Face cache layout: models--org--name/{refs/main, snapshots/<commit>/<file>}
    repo = tmp_path / "models--laion--CLIP-ViT-B-16-laion2B-s34B-b88K"
    snapshot = repo / "snapshots" / ("0" * 40)
    snapshot.mkdir(parents=True)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("0" * 40)
    assert cached_weights_file("ViT-B-16", "laion2b_s34b_b88k", tmp_path)[0] is None
    (snapshot / "open_clip_pytorch_model.bin").write_bytes(b"x")
    found, _ = cached_weights_file("ViT-B-16", "laion2b_s34b_b88k", tmp_path)
    assert found == str(snapshot / "open_clip_pytorch_model.bin")
    (snapshot / "open_clip_model.safetensors").write_bytes(b"x")  # preferred over the pickle
    found, _ = cached_weights_file("ViT-B-16", "laion2b_s34b_b88k", tmp_path)
    assert found == str(snapshot / "open_clip_model.safetensors")
