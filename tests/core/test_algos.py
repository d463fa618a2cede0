"""Algorithms: soft update, ablation switches, architectures, determinism."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from a2pr_core.algos import a2pr as a2pr_module
from a2pr_core.algos import build_algorithm, soft_update
from a2pr_core.config import resolve_algo_config
from a2pr_core.data.dataset import Batch

OBS, ACT = 5, 2


def make(algo: str = "a2pr", seed: int = 0, **overrides):
    overrides.setdefault("batch_size", 16)
    cfg = resolve_algo_config(algo, "hopper-medium", overrides)
    return build_algorithm(algo, cfg, OBS, ACT, 1.0, "cpu", seed)


def batch(seed: int = 0, n: int = 16) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        torch.randn(n, OBS, generator=g),
        torch.rand(n, ACT, generator=g) * 2 - 1,
        torch.randn(n, 1, generator=g),
        torch.randn(n, OBS, generator=g),
        (torch.rand(n, 1, generator=g) < 0.1).float(),
    )


def run(alg, steps: int) -> list[dict[str, float]]:
    out = []
    for i in range(steps):
        out.append({k: float(v) for k, v in alg.update(batch(i)).items()})
    return out


def test_soft_update_is_exact_convex_combination():
    src, tgt = nn.Linear(3, 2), nn.Linear(3, 2)
    orig = [p.detach().clone() for p in tgt.parameters()]
    soft_update(tgt, src, 0.1)
    for p, o, t in zip(src.parameters(), orig, tgt.parameters()):
        assert torch.allclose(t, p * 0.1 + o * 0.9, rtol=0, atol=1e-7)


def linear_layers(m: nn.Module) -> int:
    return sum(isinstance(x, nn.Linear) for x in m.modules())


def test_architecture_presets():
    off, pap = make(arch="official"), make(arch="paper")
    assert linear_layers(off.actor) == 4 and linear_layers(pap.actor) == 3
    assert linear_layers(off.critic) == 10 and linear_layers(pap.critic) == 8
    assert linear_layers(off.networks["value"]) == 5 and linear_layers(pap.networks["value"]) == 4
    vae = off.networks["vae"]
    assert vae.latent_dim == 2 * ACT and vae.mean.in_features == 750
    assert linear_layers(make("td3bc").actor) == 3 and linear_layers(make("iql").critic) == 6


def test_actor_updates_only_every_policy_freq_steps():
    alg = make()
    m1, m2 = alg.update(batch(0)), alg.update(batch(1))
    assert "actor_loss" not in m1 and "actor_loss" in m2


def test_without_epbl_has_no_vae_and_never_picks_vae_action():
    alg = make(use_epbl=False)
    assert "vae" not in alg.networks and "vae" not in alg.optimizers
    metrics = run(alg, 4)
    assert all("vae_loss" not in m for m in metrics)
    assert metrics[1]["vae_choice_frac"] == 0.0


def test_first_steps_match_until_the_switched_part(monkeypatch):
    """Each ablation changes exactly its own part: everything computed before it is identical."""
    base = run(make(), 2)
    # A threshold that some samples' advantages clear and some do not, so that the advantage
    # test of AAPC has something to switch off.
    with_aapc = run(make(advantage_threshold=0.05), 2)
    aapc_off = run(make(use_aapc=False, advantage_threshold=0.05), 2)
    for key in ("critic_loss", "value_loss", "vae_loss"):
        assert with_aapc[0][key] == aapc_off[0][key] and with_aapc[1][key] == aapc_off[1][key]
    w2 = resolve_algo_config("a2pr", "hopper-medium").w2
    assert 0 < with_aapc[1]["constraint_weight_mean"] < w2
    assert with_aapc[1]["actor_loss"] != aapc_off[1]["actor_loss"]
    assert aapc_off[1]["constraint_weight_mean"] == pytest.approx(w2)

    # A threshold no sample clears: EPBL reconstructs nothing, the base VAE everything.
    epbl = run(make(advantage_threshold=1e6), 1)
    base_vae = run(make(advantage_weighted_vae=False, advantage_threshold=1e6), 1)
    assert base_vae[0]["critic_loss"] == epbl[0]["critic_loss"] == base[0]["critic_loss"]
    assert base_vae[0]["value_loss"] == epbl[0]["value_loss"]
    assert epbl[0]["vae_recon_loss"] == 0.0 and base_vae[0]["vae_recon_loss"] > 0.0

    no_epbl = run(make(use_epbl=False), 1)
    assert no_epbl[0]["critic_loss"] == base[0]["critic_loss"]
    assert no_epbl[0]["value_loss"] == base[0]["value_loss"]


def test_vae_weights_are_w1_times_advantage_indicator(monkeypatch):
    seen = {}
    real = a2pr_module.losses.vae_loss

    def spy(recon, action, mean, std, weights):
        seen["w"] = weights.clone()
        return real(recon, action, mean, std, weights)

    monkeypatch.setattr(a2pr_module.losses, "vae_loss", spy)
    alg = make(w1=1.5)
    m = alg.update(batch(0))
    w = seen["w"].squeeze(1)
    assert set(w.tolist()) <= {0.0, 1.5}
    assert (w > 0).float().mean().item() == pytest.approx(m["positive_adv_frac"].item())
    make(w1=1.5, advantage_weighted_vae=False).update(batch(0))
    assert torch.all(seen["w"] == 1.5)


def test_threshold_moves_the_positive_advantage_fraction():
    low = run(make(advantage_threshold=-1e6), 1)[0]["positive_adv_frac"]
    high = run(make(advantage_threshold=1e6), 1)[0]["positive_adv_frac"]
    assert low == 1.0 and high == 0.0


def spy_actor_loss(monkeypatch) -> list[dict[str, torch.Tensor]]:
    """Record the target and weight of every actor loss A2PR computes."""
    seen: list[dict[str, torch.Tensor]] = []
    real = a2pr_module.losses.regularized_actor_loss

    def spy(lmbda, q_pi, pi, target, weight):
        seen.append(
            {"target": target.detach().clone(), "weight": torch.as_tensor(weight).clone(), "pi": pi.detach().clone()}
        )
        return real(lmbda, q_pi, pi, target, weight)

    monkeypatch.setattr(a2pr_module.losses, "regularized_actor_loss", spy)
    return seen


def test_official_weights_take_values_0_or_w2(monkeypatch):
    """The authors' weight is w2 * (1(A_vae >= eps) OR 1(A_data > eps)): never 2 w2."""
    seen = spy_actor_loss(monkeypatch)
    alg = make(w2=0.4)
    for i in range(8):
        alg.update(batch(i))
    values = {round(x, 6) for call in seen for x in call["weight"].squeeze(1).tolist()}
    assert len(seen) == 4 and values <= {0.0, 0.4} and 0.4 in values
    seen.clear()
    alg = make(w2=0.4, variant="paper")
    alg.update(batch(0)), alg.update(batch(1))
    assert torch.all(seen[-1]["weight"] == 0.4)


@pytest.mark.parametrize("variant", ["official", "paper"])
def test_without_aapc_always_constrains_with_weight_w2(monkeypatch, variant):
    seen = spy_actor_loss(monkeypatch)
    alg = make(w2=0.4, use_aapc=False, variant=variant, advantage_threshold=1e6)  # no sample clears eps_A
    metrics = run(alg, 4)
    assert len(seen) == 2
    for call in seen:
        assert torch.all(call["weight"] == 0.4)
        assert not torch.equal(call["target"], call["pi"])  # never falls back to "no constraint"
    assert metrics[1]["constraint_weight_mean"] == pytest.approx(0.4)


@pytest.mark.parametrize("use_aapc", [True, False])
@pytest.mark.parametrize("variant", ["official", "paper"])
def test_without_epbl_the_target_is_the_dataset_action(monkeypatch, variant, use_aapc):
    seen = spy_actor_loss(monkeypatch)
    alg = make(w2=0.4, use_epbl=False, variant=variant, use_aapc=use_aapc)
    metrics = run(alg, 4)
    actions = batch(3).actions
    target, weight, pi = seen[-1]["target"], seen[-1]["weight"].expand(-1, 1), seen[-1]["pi"]
    assert metrics[3]["vae_choice_frac"] == 0.0
    if not use_aapc:
        assert torch.equal(target, actions) and torch.all(weight == 0.4)
    elif variant == "official":
        # the dataset action, weighted w2 where its advantage clears eps_A
        assert torch.equal(target, actions)
        assert set(weight.squeeze(1).tolist()) <= {0.0, torch.tensor(0.4).item()}
        assert (weight > 0).double().mean().item() == pytest.approx(metrics[3]["positive_adv_frac"])
    else:
        # the paper's a_bar: the dataset action, or pi itself (no constraint) where A < eps_A
        kept = (target == actions).all(dim=1)
        assert torch.equal(target[~kept], pi[~kept]) and torch.all(weight == 0.4)
        assert 0 < kept.double().mean().item() < 1


def test_official_actor_gradient_flows_through_the_vae_path():
    """With a_tilde = VAE(s, pi) not detached, zeroing the Q term still leaves a constraint
    gradient that depends on the VAE's weights."""

    def actor_grad(perturb_vae: bool) -> torch.Tensor:
        alg = make(alpha=1e-9, advantage_threshold=-1e9, w2=1.0)
        alg.update(batch(0))
        if perturb_vae:
            with torch.no_grad():
                for p in alg.networks["vae"].decoder.parameters():
                    p.add_(0.05)
        before = [p.clone() for p in alg.actor.parameters()]
        alg.update(batch(1))
        return torch.cat([(p - b).flatten() for p, b in zip(alg.actor.parameters(), before)])

    assert not torch.allclose(actor_grad(False), actor_grad(True))


@pytest.mark.parametrize(
    "algo, overrides, steps",
    [
        ("a2pr", {}, 1000),
        ("a2pr", {"variant": "paper", "arch": "paper"}, 200),
        ("td3bc", {}, 1000),
        ("iql", {}, 1000),
        ("iql", {"variant": "deterministic"}, 200),
    ],
)
def test_same_seed_gives_identical_losses(algo, overrides, steps):
    torch.set_num_threads(1)
    a, b = make(algo, seed=3, **overrides), make(algo, seed=3, **overrides)
    from a2pr_core.data.dataset import TransitionBuffer  # noqa: F401  (sampling below uses the generator)

    data = batch(0, n=512)

    def losses(alg):
        out = []
        for _ in range(steps):
            idx = torch.randint(0, 512, (16,), generator=alg.generator)
            m = alg.update(Batch(*(x[idx] for x in data)))
            out.append(torch.stack([m[k] for k in sorted(m)]))
        return out

    la, lb = losses(a), losses(b)
    assert all(torch.equal(x, y) for x, y in zip(la, lb))
    c = make(algo, seed=4, **overrides)
    lc = losses(c) if steps <= 200 else None
    if lc is not None:
        assert not all(torch.equal(x, y) for x, y in zip(la, lc))


def test_iql_deterministic_variant_starts_from_the_earlier_iqls_weights():
    """variant=deterministic builds its networks in the earlier IQL's order (critic, actor, V,
    torch's default initialization), so runs made with it start from the same weights."""
    from a2pr_core.algos.base import seeded_init
    from a2pr_core.nets import ARCHS, Actor, TwinQ, ValueNet

    cfg = resolve_algo_config("iql", "hopper-medium", {"variant": "deterministic"})
    alg = build_algorithm("iql", cfg, 11, 3, 1.0, "cpu", 7)
    arch = ARCHS["baseline"]

    def earlier():
        critic = TwinQ(11, 3, arch.critic)
        return {"actor": Actor(11, 3, arch.actor, 1.0), "critic": critic, "value": ValueNet(11, arch.value)}

    for name, module in seeded_init(7, earlier).items():
        for (k, v), (k2, v2) in zip(module.state_dict().items(), alg.networks[name].state_dict().items()):
            assert k == k2 and torch.equal(v, v2), f"{name}.{k}"
