"""ddpg.precision: which precision is in force where, what computes in bf16 and what stays fp32."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import dcrl.core.device
from dcrl.core.config import DDPGConfig, RunConfig
from dcrl.core.device import Precision, resolve_precision
from dcrl.core.envs import task_spec
from dcrl.core.errors import ConfigError
from dcrl.services.learner import DDPG, TransitionBatch

from .test_learner import random_batch as learner_batch

torch.set_num_threads(1)

PUSH = task_spec("FetchPush-v4")
NETS = DDPGConfig(hidden_size=64, batch_size=32, precision=Precision.FP32)  # each test names the precision it tests
CPU_HAS_BF16 = bool(dcrl.core.device.cpu_flags() & {"avx512_bf16", "amx_bf16"})
needs_bf16 = pytest.mark.skipif(not CPU_HAS_BF16, reason="this CPU has no native bf16 (avx512_bf16 or amx_bf16)")


def random_batch(rng: np.random.Generator) -> TransitionBatch:
    return learner_batch(rng, size=256)


@pytest.mark.parametrize("flags", [{"avx512_bf16"}, {"amx_bf16", "avx512f"}])
def test_auto_is_bf16_on_a_cpu_with_bf16_instructions(monkeypatch, flags):
    monkeypatch.setattr(dcrl.core.device, "cpu_flags", lambda: flags)
    assert resolve_precision(Precision.AUTO, "cpu") is Precision.BF16
    assert resolve_precision(Precision.BF16, "cpu") is Precision.BF16


def test_auto_is_fp32_and_bf16_refused_on_a_cpu_without_them(monkeypatch):
    monkeypatch.setattr(dcrl.core.device, "cpu_flags", lambda: {"avx2", "avx512f"})
    assert resolve_precision(Precision.AUTO, "cpu") is Precision.FP32
    assert resolve_precision(Precision.FP32, "cpu") is Precision.FP32
    with pytest.raises(ConfigError, match=r"ddpg.precision = bf16, but this CPU has neither avx512_bf16 nor amx_bf16"):
        resolve_precision(Precision.BF16, "cpu")
    with pytest.raises(ConfigError, match="allowed here: fp32 or auto"):
        RunConfig(ddpg=DDPGConfig(precision=Precision.BF16)).check_device()


def test_a_bf16_config_is_read_on_a_host_without_bf16_and_refused_only_for_its_learner(monkeypatch):
    # The learner's config.json, as the curriculum or an actor on another host reads it: nothing there computes in
    # the learner's precision, so only a learner (check_device, at its start) refuses it.
    monkeypatch.setattr(dcrl.core.device, "cpu_flags", lambda: {"avx2", "avx512f"})
    learners = RunConfig(ddpg=DDPGConfig(precision=Precision.BF16), device="cpu").to_dict()
    elsewhere = RunConfig.from_dict(learners).resolved()
    assert elsewhere.ddpg.precision is Precision.BF16
    with pytest.raises(ConfigError, match="ddpg.precision = bf16, but this CPU has neither"):
        elsewhere.check_device()


def test_tf32_is_refused_off_cuda_and_names_are_parsed():
    with pytest.raises(ConfigError, match="tf32 on device cpu"):
        resolve_precision(Precision.TF32, "cpu")
    assert resolve_precision("fp32", "cpu") is Precision.FP32  # type: ignore[arg-type]


def test_config_json_records_the_precision_in_force(monkeypatch):
    monkeypatch.setattr(dcrl.core.device, "cpu_flags", lambda: {"avx512_bf16"})
    resolved = RunConfig(ddpg=DDPGConfig(precision=Precision.AUTO), device="cpu").resolved()
    assert resolved.ddpg.precision is Precision.BF16
    assert resolved.to_dict()["ddpg"]["precision"] == "bf16"
    assert RunConfig.from_dict(resolved.to_dict()).ddpg.precision is Precision.BF16
    with pytest.raises(ConfigError, match="ddpg.precision"):
        RunConfig.from_dict({"ddpg": {"precision": "fp16"}})


@needs_bf16
def test_under_bf16_the_hidden_layers_compute_in_bf16_and_each_output_layer_in_fp32():
    ddpg = DDPG(PUSH, dataclasses.replace(NETS, precision=Precision.BF16), seed=0)
    dtypes: dict[str, list[torch.dtype]] = {}
    for network_name in ("actor", "critic", "target_actor", "target_critic"):
        for index, layer in enumerate(getattr(ddpg, network_name).net):
            if isinstance(layer, torch.nn.Linear):
                key = f"{network_name}.{index}"

                def record(module, inputs, output, key=key):
                    dtypes.setdefault(key, []).append(output.dtype)

                layer.register_forward_hook(record)
    ddpg.update(random_batch(np.random.default_rng(0)))
    last = len(ddpg.critic.net) - 1
    for key, seen in dtypes.items():
        expected = torch.float32 if key.endswith(f".{last}") else torch.bfloat16
        assert set(seen) == {expected}, key
    # The weights, their gradients and Adam's moments stay fp32: that is what checkpoints hold.
    for parameter in (*ddpg.actor.parameters(), *ddpg.critic.parameters(), *ddpg.target_critic.parameters()):
        assert parameter.dtype == torch.float32
    for optimizer in (ddpg.actor_optimizer, ddpg.critic_optimizer):
        for state in optimizer.state.values():
            assert state["exp_avg"].dtype == state["exp_avg_sq"].dtype == torch.float32
    # Acting is fp32 whatever the learner trains in.
    assert ddpg.act(np.zeros((2, PUSH.observation_dim), np.float32), np.zeros((2, 3), np.float32)).dtype == np.float32


@needs_bf16
def test_a_bf16_update_follows_the_fp32_update_closely_but_not_exactly():
    batches = [random_batch(np.random.default_rng(i)) for i in range(5)]
    results = {}
    initial = torch.cat([p.detach().flatten() for p in DDPG(PUSH, NETS, seed=3).critic.parameters()])
    for precision in (Precision.FP32, Precision.BF16):
        ddpg = DDPG(PUSH, dataclasses.replace(NETS, precision=precision, target_update_interval=2), seed=3)
        metrics = [ddpg.update(batch) for batch in batches]
        results[precision] = (metrics, torch.cat([p.detach().flatten() for p in ddpg.critic.parameters()]))
    (fp32_metrics, fp32_critic), (bf16_metrics, bf16_critic) = results[Precision.FP32], results[Precision.BF16]
    for exact, approximate in zip(fp32_metrics, bf16_metrics, strict=True):
        assert approximate.critic_loss == pytest.approx(exact.critic_loss, rel=0.02, abs=1e-3)
        assert approximate.mean_q == pytest.approx(exact.mean_q, rel=0.02, abs=1e-3)
    assert not torch.equal(fp32_critic, bf16_critic)  # bf16 was really in force
    # Five Adam steps of lr 1e-3 move each weight by up to 5e-3, whatever its gradient's size; bf16 changes that
    # movement little on average (a weight whose gradient is near 0 may step the other way).
    movement = (fp32_critic - initial).abs().mean()
    assert (fp32_critic - bf16_critic).abs().mean() < 0.2 * movement


@needs_bf16
def test_a_checkpoint_resumes_in_the_other_precision():
    rng = np.random.default_rng(1)
    bf16 = DDPG(PUSH, dataclasses.replace(NETS, precision=Precision.BF16), seed=0)
    for _ in range(3):
        bf16.update(random_batch(rng))
    state = bf16.state_dict()
    fp32 = DDPG(PUSH, NETS, seed=1)
    fp32.load_state_dict(state)
    for name in ("actor", "critic", "target_actor", "target_critic"):
        for key, tensor in getattr(fp32, name).state_dict().items():
            assert tensor.dtype == torch.float32
            assert torch.equal(tensor, state[name][key])
    fp32.update(random_batch(rng))  # and it trains on
    assert fp32.updates == 4


@pytest.mark.skipif(not torch.cuda.is_available(), reason="torch sees no GPU")
@pytest.mark.parametrize("precision", [Precision.TF32, Precision.AUTO, Precision.FP32])
def test_on_a_gpu_every_precision_it_supports_trains(precision):
    ddpg = DDPG(PUSH, dataclasses.replace(NETS, precision=precision), seed=0, device="cuda")
    metrics = ddpg.update(random_batch(np.random.default_rng(0)))
    assert np.isfinite([metrics.critic_loss, metrics.actor_loss, metrics.mean_q]).all()
    assert all(parameter.dtype == torch.float32 for parameter in ddpg.critic.parameters())
