"""bench/concurrency.py's batched option computes what K separate models compute: the rewards of each run's
frames through its own adapters (against peft's own forward of that run's model), and the adapter gradients of
the summed per-run losses (against each model's own backward)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def concurrency(tmp_path_factory):
    bench = Path(__file__).resolve().parents[1] / "bench"
    sys.path.insert(0, str(bench))  # the bench scripts import their results_file helper by name
    try:
        spec = importlib.util.spec_from_file_location("bench_concurrency", bench / "concurrency.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(bench))
    return module


def test_batched_rewards_and_gradients_equal_each_runs_own_model(concurrency):
    runs = 3
    batched = concurrency.Batched("cpu", runs)
    with torch.no_grad():  # adapters far from zero, so that a wrong run's adapters would show
        for b in batched.b:
            b.normal_(0.0, 0.05)
    for k, model in enumerate(batched.models):  # the same adapters in each run's own peft model
        layers = [m for _, m in model.visual.named_modules() if hasattr(m, "lora_A")]
        with torch.no_grad():
            for i, layer in enumerate(layers):
                layer.lora_A["default"].weight.copy_(batched.a[i][k])
                layer.lora_B["default"].weight.copy_(batched.b[i][k])
        model.mark_adapters_changed()
    x = torch.randn(runs, 5, 3, 64, 64, generator=torch.Generator().manual_seed(0))

    rewards = batched.rewards(x, train=False)
    own = torch.stack([m.reference_reward(x[k]) for k, m in enumerate(batched.models)])
    assert torch.allclose(rewards, own, atol=1e-5)
    base_only = torch.stack([batched.models[0].reference_reward(x[k]) for k in range(runs)])
    assert (rewards - base_only).abs().max() > 1e-3  # the runs' adapters matter

    # Gradients (no dropout: eval-mode forward with autograd through the stacked adapters).
    for layer in [m for _, m in batched.model.visual.named_modules() if hasattr(m, "lora_dropout")]:
        layer.lora_dropout["default"].p = 0.0
    batched.rewards(x, train=True).square().mean(dim=1).sum().backward()
    for k, model in enumerate(batched.models):
        for m in [m for _, m in model.visual.named_modules() if hasattr(m, "lora_dropout")]:
            m.lora_dropout["default"].p = 0.0
        model.reward_train(x[k]).square().mean().backward()
        layers = [m for _, m in model.visual.named_modules() if hasattr(m, "lora_A")]
        for i, layer in enumerate(layers):
            assert torch.allclose(batched.a[i].grad[k], layer.lora_A["default"].weight.grad, atol=1e-5)
            assert torch.allclose(batched.b[i].grad[k], layer.lora_B["default"].weight.grad, atol=1e-5)
