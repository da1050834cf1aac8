"""SPEC 3b, 4, 7: world-model alignment, ensemble stop-gradient, imagination."""

import pytest
import torch

from simulus.nn.controller import ControllerConfig
from simulus.nn.factory import build_networks
from simulus.nn.imagination import TokenWorld, imagine
from simulus.nn.retnet import RetNetConfig
from simulus.nn.world_model import WorldModelConfig
from simulus.spec import ActionSpec, ModalitySpec, ObsSpec

SPEC = ObsSpec((ModalitySpec("vector", (3,)), ModalitySpec("categorical", (2,), (3, 4)),
                ModalitySpec("grid", (2, 2), (3, 2))))


def _nets(action=ActionSpec("discrete", 3), context=1, **ctrl):
    torch.manual_seed(0)
    wm_cfg = WorldModelConfig(retnet=RetNetConfig(d_model=16, num_layers=2, num_heads=2, dropout=0.0, decay_blocks=(1, 2)),
                              context=context)
    return build_networks(SPEC, action, world_model=wm_cfg,
                          controller=ControllerConfig(lstm_dim=16, fuser=(16,), embed_dim=4, **ctrl))


def _batch(nets, b=4, T=5):
    g = torch.Generator().manual_seed(1)
    obs = {"vector": torch.randn(b, T, 3, generator=g), "categorical": torch.stack(
        [torch.randint(0, 3, (b, T), generator=g), torch.randint(0, 4, (b, T), generator=g)], -1),
        "grid": torch.stack([torch.randint(0, 3, (b, T, 2, 2), generator=g), torch.randint(0, 2, (b, T, 2, 2), generator=g)], -1)}
    tokens = nets.tokenizer.encode(obs)
    if nets.action_tokenizer.continuous:
        act = torch.rand(b, T, nets.action_tokenizer.tokens_per_action, generator=g) * 2 - 1
    else:
        act = torch.randint(0, 3, (b, T), generator=g)
    return tokens, nets.action_tokenizer.encode(act), act


def _embedding_grad(nets, tokens, act_tok, mask, key):
    wm = nets.world_model.eval()
    captured = {}

    def hook(_m, _inp, out):
        out.retain_grad()
        captured["x"] = out
        return out

    h = wm.embedding.register_forward_hook(hook)
    b, T = mask.shape
    out = wm(tokens, act_tok, torch.randn(b, T), torch.randint(0, 2, (b, T)), mask)
    h.remove()
    out.logs[key].backward()
    K = wm.layout.tokens_per_block
    return captured["x"].grad.abs().sum(-1).view(b, T, K)  # per block, per token


@pytest.mark.parametrize("key", ["termination_loss", "reward_loss"])
def test_spec3b_reward_and_termination_follow_the_action_of_their_block(key):
    """d_t and r_t follow a_t: their loss must depend on a_t and on nothing after block t.
    A head trained one step off (on the state before a_t) fails this."""
    nets = _nets()
    tokens, act_tok, _ = _batch(nets)
    t = 2
    mask = torch.zeros(4, 5)
    mask[:, : t + 1] = 1
    g = _embedding_grad(nets, tokens, act_tok, mask, key)
    K_obs = nets.world_model.layout.tokens_per_obs
    assert g[:, t, K_obs:].sum() > 0  # the action a_t of block t
    assert g[:, t + 1:].sum() == 0  # nothing of later blocks


def test_spec3_teacher_forced_block_predictions_equal_the_imagination_steps():
    """``WorldModel.predict_blocks`` (all blocks of real segments in one parallel pass, as
    training reads them) gives, at block t, the reward and termination probability that
    ``WorldModel.step`` gives when the same blocks are fed one at a time."""
    nets = _nets()
    wm = nets.world_model.eval()
    tokens, act_tok, _ = _batch(nets)
    reward, done = wm.predict_blocks(tokens, act_tok)
    assert reward.shape == done.shape == (4, 5) and ((done >= 0) & (done <= 1)).all()
    state = None
    for t in range(5):
        step = wm.step(state, {k: v[:, t] for k, v in tokens.items()}, act_tok[:, t])
        torch.testing.assert_close(step.reward, reward[:, t], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(step.done_prob, done[:, t], rtol=1e-4, atol=1e-5)
        state = step.state
    assert reward.std() > 0  # the check compares something that varies


def test_spec3b_observation_loss_does_not_see_its_target():
    nets = _nets(context=3)
    tokens, act_tok, _ = _batch(nets)
    mask = torch.zeros(4, 5)
    mask[:, :4] = 1  # obs targets: block 3 only (context 3 masks 0..2)
    g = _embedding_grad(nets, tokens, act_tok, mask, "obs_loss")
    assert g[:, 3:].sum() == 0
    assert g[:, 2].sum() > 0


def test_spec4_ensemble_loss_does_not_reach_the_backbone():
    nets = _nets()
    tokens, act_tok, _ = _batch(nets)
    wm = nets.world_model
    out = wm(tokens, act_tok, torch.randn(4, 5), torch.zeros(4, 5), torch.ones(4, 5))
    out.logs["ensemble_loss"].backward()
    for name, p in wm.named_parameters():
        if name.startswith("ensemble."):
            continue
        assert p.grad is None or p.grad.abs().sum() == 0, name
    assert all(p.grad is not None for p in wm.ensemble.parameters())
    assert out.per_sample_loss.shape == (4,)


def test_spec4_each_member_trains_on_its_own_share():
    """Member m's loss reaches member m's weights from its own rows only: 8 rows, 4 members,
    2 rows each; a member's gradient changes when one of its rows does, and no other's."""
    nets = _nets()
    tokens, act_tok, _ = _batch(nets, b=8)
    wm = nets.world_model

    def member_grads(tok):
        wm.zero_grad(set_to_none=True)
        torch.manual_seed(5)
        wm(tok, act_tok, torch.zeros(8, 5), torch.zeros(8, 5), torch.ones(8, 5)).logs["ensemble_loss"].backward()
        w1 = wm.ensemble.weights["vector"]["w1"].grad
        return w1.clone()

    base = member_grads(tokens)
    assert base.shape[0] == 4 and all(base[m].abs().sum() > 0 for m in range(4))
    torch.manual_seed(5)
    where = torch.argsort(torch.randperm(8))  # the forward's draw: member m owns rows where[m::4]
    row = int(where[1])  # one of member 1's
    changed = {k: v.clone() for k, v in tokens.items()}
    changed["vector"][row] = (changed["vector"][row] + 7) % nets.world_model.layout.obs_vocab["vector"][0]
    moved = member_grads(changed)
    differs = [not torch.allclose(moved[m], base[m]) for m in range(4)]
    assert differs == [m == 1 for m in range(4)], differs


def test_spec4_stacked_ensemble_equals_separate_heads_and_loads_their_checkpoints():
    """EnsembleHeads (issue 13: one batched product for all members) computes what E separate
    ObservationHeads with the same weights compute (rtol 1e-5), its initial weights are the ones
    E separate heads would draw, and a state dict with per-member heads loads into it."""
    from simulus.nn.world_model import EnsembleHeads, ObservationHeads

    nets = _nets()
    layout, d = nets.world_model.layout, nets.world_model.cfg.retnet.d_model
    torch.manual_seed(2)
    separate = torch.nn.ModuleList(ObservationHeads(layout, d) for _ in range(3))
    torch.manual_seed(2)
    stacked = EnsembleHeads(layout, d, 3)
    old_state = {f"ens.{k}": v for k, v in separate.state_dict().items()}
    fresh = EnsembleHeads(layout, d, 3)
    missing = fresh.load_state_dict({k[len("ens."):]: v for k, v in old_state.items()})
    assert not missing.missing_keys and not missing.unexpected_keys
    for a, b in zip(stacked.state_dict().values(), fresh.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)  # same initial draws

    pop = torch.randn(5, layout.tokens_per_obs, d)
    shared = stacked.shared(pop)
    rows = torch.randn(3, 2, 4, layout.tokens_per_obs, d)
    own = stacked(rows)
    some = stacked(rows[[2, 0]], torch.tensor([2, 0]))
    for m, head in enumerate(separate):
        ref_shared, ref_own = head(pop), head(rows[m])
        for kind in ref_shared:
            for c in range(len(ref_shared[kind])):
                torch.testing.assert_close(shared[kind][c][m], ref_shared[kind][c], rtol=1e-5, atol=1e-5)
                torch.testing.assert_close(own[kind][c][m], ref_own[kind][c], rtol=1e-5, atol=1e-5)
    for p, m in enumerate([2, 0]):
        ref = separate[m](rows[m])
        for kind in ref:
            torch.testing.assert_close(some[kind][0][p], ref[kind][0], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("action", [ActionSpec("discrete", 3), ActionSpec("continuous", 2)])
def test_spec7_imagination_shapes_and_context_alignment(action):
    nets = _nets(action, context=2)
    b, L, H = 3, 6, 4
    tokens, act_tok, acts = _batch(nets, b=b, T=L)
    mask = torch.ones(b, L)
    ro = imagine(TokenWorld(nets.world_model, nets.action_tokenizer), nets.controller, tokens, acts, mask, H, 2)
    assert ro.extrinsic.shape == (b, H) and ro.intrinsic.shape == (b, H) and ro.value_logits.shape[:2] == (b, H + 1)
    assert torch.all(ro.intrinsic >= 0)
    # The rollout's first observation is the last real step: the one the WM context ends with.
    for k in tokens:
        torch.testing.assert_close(ro.obs_tokens[k][:, 0], tokens[k][:, L - 1])
    out = nets.controller.loss(ro.logits, ro.actions, ro.value_logits, ro.rewards(1.0, 1.0), ro.dones)
    out.loss.backward()
    assert nets.controller.actor.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in nets.world_model.parameters())


def test_spec7_world_start_feeds_the_context_blocks_before_its_step():
    """TokenWorld.start(context, at) = reset on steps at-context+1 .. at-1, returning o_at: its
    first rollout step equals the world model's step after observing exactly those blocks."""
    nets = _nets(context=3)
    world = TokenWorld(nets.world_model, nets.action_tokenizer)
    tokens, act_tok, _ = _batch(nets, b=2, T=6)
    nets.world_model.eval()
    torch.manual_seed(0)
    o = world.start(tokens, act_tok, 3, at=4)
    for k in tokens:
        torch.testing.assert_close(o[k], tokens[k][:, 4])
    first = world.step(o, act_tok[:, 4])
    torch.manual_seed(0)
    world.reset({k: v[:, 2:4] for k, v in tokens.items()}, act_tok[:, 2:4])
    ref = world.step({k: v[:, 4] for k, v in tokens.items()}, act_tok[:, 4])
    torch.testing.assert_close(first.done_prob, ref.done_prob)
    torch.testing.assert_close(first.reward, ref.reward)
    # the default ends at the last step; a context of one step feeds no block
    assert all(torch.equal(v, tokens[k][:, 5]) for k, v in world.start(tokens, act_tok, 3).items())
    world.start(tokens, act_tok, 1, at=0)
    assert world.state is None
    with pytest.raises(ValueError, match="context of 4 steps ending at step 2"):
        world.start(tokens, act_tok, 4, at=2)


def test_spec7_imagination_rejects_padded_context():
    nets = _nets(context=2)
    tokens, act_tok, acts = _batch(nets, b=2, T=4)
    mask = torch.ones(2, 4)
    mask[0, 2] = 0
    with pytest.raises(ValueError, match="context"):
        imagine(TokenWorld(nets.world_model, nets.action_tokenizer), nets.controller, tokens, acts, mask, 3, 2)


def test_spec7_burn_in_feeds_actions():
    """Burn-in interleaves actions like acting does: changing a burn-in action changes the state."""
    from simulus.nn.imagination import burn_in
    nets = _nets()
    tokens, _, acts = _batch(nets, b=2, T=4)
    s1 = burn_in(nets.controller, tokens, acts, torch.ones(2, 4))
    acts2 = acts.clone()
    acts2[:, 1] = (acts2[:, 1] + 1) % 3
    s2 = burn_in(nets.controller, tokens, acts2, torch.ones(2, 4))
    assert not torch.allclose(s1.cores[0][0], s2.cores[0][0])


@pytest.mark.parametrize("micro_batch", [1, 3, 7])
def test_accumulated_micro_batches_equal_the_whole_batch(micro_batch):
    """Gradient accumulation (issue 13): the world model's step in micro-batches gives the
    whole batch's loss, logs, per-sample losses (priorities) and gradients, up to float
    rounding (rtol 1e-5), with the ensemble members trained on the same rows."""
    nets = _nets(context=2)
    wm = nets.world_model
    b, T = 7, 5
    tokens, act_tok, _ = _batch(nets, b=b, T=T)
    g = torch.Generator().manual_seed(3)
    rewards, terminated = torch.randn(b, T, generator=g), torch.rand(b, T, generator=g) < 0.2
    mask = torch.ones(b, T)
    mask[0, :2] = 0  # a padded segment start
    mask[3, :1] = 0

    def grads():
        out = {n: p.grad.clone() for n, p in wm.named_parameters() if p.grad is not None}
        wm.zero_grad(set_to_none=True)
        return out

    torch.manual_seed(11)
    whole = wm(tokens, act_tok, rewards, terminated, mask)
    whole.loss.backward()
    expected = grads()
    torch.manual_seed(11)
    parts = wm.accumulate(tokens, act_tok, rewards, terminated, mask, None, micro_batch, lambda loss: loss.backward())
    got = grads()
    torch.testing.assert_close(parts.loss, whole.loss.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(parts.per_sample_loss, whole.per_sample_loss, rtol=1e-5, atol=1e-6)
    assert parts.logs.keys() == whole.logs.keys()
    for k in whole.logs:
        torch.testing.assert_close(parts.logs[k], whole.logs[k].detach(), rtol=1e-5, atol=1e-6, msg=k)
    assert expected.keys() == got.keys() and any(n.startswith("ensemble.") for n in expected)
    for n in expected:
        torch.testing.assert_close(got[n], expected[n], rtol=1e-5, atol=1e-6, msg=n)


def test_micro_batch_is_chosen_from_the_activation_budget_and_leaves_the_rngs_alone():
    """optim.micro_batch 0 (issue 13): the activation budget over what one segment saves for
    backward, measured once without changing any training draw."""
    from simulus.modules.optim import OptimConfig, saved_activation_bytes
    from simulus.modules.world_model import WorldModelModule

    nets = _nets(context=2)
    tokens, act_tok, acts = _batch(nets, b=6, T=5)
    batch = {"obs": {"vector": torch.zeros(6, 5, 3), "categorical": torch.zeros(6, 5, 2, dtype=torch.long),
                     "grid": torch.zeros(6, 5, 2, 2, 2, dtype=torch.long)},
             "actions": acts, "rewards": torch.zeros(6, 5), "terminated": torch.zeros(6, 5), "mask": torch.ones(6, 5)}
    module = WorldModelModule(nets.world_model, OptimConfig(), nets.tokenizer, nets.action_tokenizer)
    inputs = module.inputs(batch)
    seg = saved_activation_bytes(lambda: nets.world_model({k: v[:1] for k, v in inputs[0].items()}, inputs[1][:1],
                                                          inputs[2][:1], inputs[3][:1], inputs[4][:1]),
                                 nets.world_model)
    assert seg > 0
    for budget_segments, expected in ((3.5, 3), (4.5, 3), (0.2, 1), (100.0, 6)):  # 6 in passes of <= 4: 3 + 3
        module = WorldModelModule(nets.world_model, OptimConfig(activation_budget_gb=budget_segments * seg / 2**30),
                                  nets.tokenizer, nets.action_tokenizer)
        torch.manual_seed(0)
        assert module.micro_batch_for(inputs) == expected
        after = torch.rand(3)
        torch.manual_seed(0)
        torch.testing.assert_close(after, torch.rand(3), rtol=0, atol=0)
    fixed = WorldModelModule(nets.world_model, OptimConfig(micro_batch=2), nets.tokenizer, nets.action_tokenizer)
    calls = []
    fixed.net.accumulate = lambda *a: calls.append(a[6]) or type(nets.world_model).accumulate(fixed.net, *a)
    out = fixed.backward_step(batch, lambda loss: loss.backward())
    assert calls == [2] and out.per_sample_loss.shape == (6,)


def test_bf16_autocast_world_model_loss_matches_fp32_within_2_percent():
    """Precision (issue 13): under bf16 autocast (``trainer.precision: bf16-mixed``) the
    world-model loss and priorities stay within 2% (relative) of fp32 on the same batch,
    and the gradients point the same way (cosine > 0.99)."""
    nets = _nets(context=2)
    wm = nets.world_model
    tokens, act_tok, _ = _batch(nets, b=6, T=5)
    g = torch.Generator().manual_seed(4)
    rewards, terminated, mask = torch.randn(6, 5, generator=g), torch.zeros(6, 5), torch.ones(6, 5)

    def run(bf16):
        wm.zero_grad(set_to_none=True)
        torch.manual_seed(2)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = wm(tokens, act_tok, rewards, terminated, mask)
        out.loss.backward()
        grad = torch.cat([p.grad.flatten() for p in wm.parameters() if p.grad is not None])
        return out, grad

    full, g32 = run(False)
    half, g16 = run(True)
    torch.testing.assert_close(half.loss.float(), full.loss, rtol=0.02, atol=0.0)
    torch.testing.assert_close(half.per_sample_loss.float(), full.per_sample_loss, rtol=0.02, atol=0.0)
    assert torch.nn.functional.cosine_similarity(g16, g32, dim=0) > 0.99


def test_a_bf16_mixed_fit_trains_every_phase(fit_tiny):
    """``--trainer.precision bf16-mixed`` (Lightning's autocast) runs the whole loop on a CPU."""
    cli = fit_tiny("--trainer.precision", "bf16-mixed", "--trainer.max_epochs", "1")
    metrics = {k: float(v) for k, v in cli.trainer.callback_metrics.items()}
    for phase in ("world_model", "controller"):
        assert torch.isfinite(torch.tensor(metrics[f"{phase}/loss"])), phase


def test_activation_checkpointing_gives_the_same_loss_and_gradients():
    """``retnet.activation_checkpointing`` recomputes each layer in the backward pass
    (the joint real + prediction-token stream, the last layer without hidden outputs):
    same loss and gradients as storing the activations."""
    results = []
    for checkpointing in (False, True):
        nets = _nets(context=2)
        nets.world_model.backbone.cfg.activation_checkpointing = checkpointing
        wm = nets.world_model.train()
        tokens, act_tok, _ = _batch(nets, b=4, T=5)
        out = wm(tokens, act_tok, torch.randn(4, 5, generator=torch.Generator().manual_seed(2)),
                 torch.zeros(4, 5), torch.ones(4, 5))
        out.loss.backward()
        results.append((out.loss.detach(), [p.grad.clone() for p in wm.parameters() if p.grad is not None]))
    (loss_a, grads_a), (loss_b, grads_b) = results
    torch.testing.assert_close(loss_a, loss_b, rtol=1e-6, atol=1e-6)
    assert len(grads_a) == len(grads_b) > 0
    for a, b in zip(grads_a, grads_b):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_spec1_weight_decay_reaches_the_stacked_ensemble_matrices_only():
    """SPEC 1: WM weight decay on weight matrices only. The stacked ensemble's two linear
    weights are decayed like any nn.Linear weight; its biases and norm affines are not."""
    from simulus.modules.optim import OptimConfig, param_groups

    wm = _nets().world_model
    decay, no_decay = param_groups(wm, OptimConfig(weight_decay=0.05, decay_matrices_only=True))
    names = {id(p): n for n, p in wm.named_parameters()}
    decayed = {names[id(p)] for p in decay["params"]}
    ensemble = {n for n in names.values() if n.startswith("ensemble.")}
    assert {n for n in ensemble if n in decayed} == {n for n in ensemble if n.endswith((".w1", ".w2"))}
    assert any(n.endswith(".w1") for n in ensemble) and no_decay["weight_decay"] == 0.0
    assert "obs_heads.heads.vector.0.weight" in decayed and "obs_heads.heads.vector.0.bias" not in decayed


def test_a_checkpoint_of_the_per_member_ensemble_resumes_with_its_adamw_state_stacked():
    """Weights and the world model's AdamW state written when the ensemble had one module per
    member (before 43dedf0) load into the stacked layout, and the next AdamW step is the one the
    per-member layout would have taken (AdamW is elementwise)."""
    import copy

    from simulus.modules.optim import OptimConfig, make_optimizer
    from simulus.modules.world_model import WorldModelModule
    from simulus.nn.world_model import EnsembleHeads, ObservationHeads

    nets = _nets()
    wm = nets.world_model
    ens = wm.ensemble
    # the per-member layout, holding the same weights
    legacy = copy.deepcopy(wm)
    heads = torch.nn.ModuleList(ObservationHeads(wm.layout, wm.cfg.retnet.d_model) for _ in range(len(ens)))
    with torch.no_grad():
        for m, head in enumerate(heads):
            for kind in wm.layout.obs_tokens:
                for name, (suffix, transpose) in EnsembleHeads.LEGACY.items():
                    stacked = ens.weights[kind][name][m]
                    layer, attr = suffix.split(".")
                    getattr(head.heads[kind][int(layer)], attr).copy_(stacked.t() if transpose else stacked[0])
    legacy.ensemble = heads
    cfg = OptimConfig(lr=1e-2, weight_decay=0.05, decay_matrices_only=True)
    opt_new, opt_old = make_optimizer(wm, cfg), make_optimizer(legacy, cfg)
    g = torch.Generator().manual_seed(0)
    for _ in range(2):  # the same gradients in both layouts
        for p in wm.parameters():
            p.grad = torch.randn(p.shape, generator=g)
        new_of = dict(wm.named_parameters())
        for n, p in legacy.named_parameters():
            if n.startswith("ensemble."):
                m, _, kind, layer, attr = n.split(".")[1:]
                name = next(k for k, (sfx, _) in EnsembleHeads.LEGACY.items() if sfx == f"{layer}.{attr}")
                grad = new_of[f"ensemble.weights.{kind}.{name}"].grad[int(m)]
                # contiguous, as autograd makes them (the fused AdamW reads a grad in its memory order)
                p.grad = grad.t().contiguous() if EnsembleHeads.LEGACY[name][1] else grad[0].clone()
            else:
                p.grad = new_of[n].grad.clone()
        opt_new.step()
        opt_old.step()

    resumed = copy.deepcopy(wm)
    resumed.load_state_dict(legacy.state_dict())  # the per-member weights, stacked by the pre-hook
    for (n, a), b in zip(wm.state_dict().items(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7, msg=lambda m, n=n: f"{n}: {m}")
    module = WorldModelModule(resumed, cfg, nets.tokenizer, nets.action_tokenizer)
    opt = make_optimizer(resumed, cfg)
    opt.load_state_dict(module.upgrade_optimizer_state(opt_old.state_dict()))
    expected = opt_new.state_dict()
    got = opt.state_dict()
    assert [len(gr["params"]) for gr in got["param_groups"]] == [len(gr["params"]) for gr in expected["param_groups"]]
    for i, entry in expected["state"].items():
        for k, v in entry.items():
            torch.testing.assert_close(got["state"][i][k], v, rtol=1e-6, atol=1e-8, msg=f"{i} {k}")
    with pytest.raises(ValueError, match="per-member ensemble layout"):
        module.upgrade_optimizer_state(opt_new.state_dict())  # already stacked: not the legacy counts


def _losses_on_every_pop_call(wm, tokens, act_tok, rewards, terminated, mask):
    """The world-model losses as first written (issue 42's reference): POP calls 0..T, the
    observation and ensemble heads on every block, the context blocks masked out."""
    from simulus.nn.world_model import observation_ce

    b, T = mask.shape
    pop = wm.backbone(wm.embedding(tokens, act_tok), pop="blocks", hidden=False).pop  # (B, T + 1, K_obs, d)
    mask = mask.float()
    obs_mask = mask.clone()
    obs_mask[:, : wm.cfg.context] = 0
    obs_ce = observation_ce(wm.obs_heads(pop[:, :T]), tokens)
    latent = pop[:, 1:, -1]
    reward_loss = wm.regression.loss(wm.reward_head(latent), rewards)
    term = torch.nn.functional.cross_entropy(wm.termination_head(latent).flatten(0, 1), terminated.long().flatten(),
                                             reduction="none").view(b, T)
    ens_ce = wm._ensemble_ce(pop[:, :T].detach(), tokens, None)

    def mean(v, w):
        return (v * w).sum() / w.sum().clamp_min(1.0)

    per_sample = (obs_ce * obs_mask).sum(1) / obs_mask.sum(1).clamp_min(1) + (reward_loss * mask).sum(1) / mask.sum(1)
    logs = {"obs_loss": mean(obs_ce, obs_mask), "reward_loss": mean(reward_loss, mask),
            "termination_loss": mean(term, mask), "ensemble_loss": mean(ens_ce, obs_mask)}
    return sum(logs.values()), logs, per_sample


@pytest.mark.parametrize("context", [1, 2])
def test_losses_and_gradients_equal_those_of_every_pop_call_and_every_head(context):
    """The world model runs POP calls 1..T and its observation heads on the blocks after the
    context only (issue 42): what the loss discarded is no longer computed, and the loss,
    its parts, the per-sample priorities and every gradient are those of the full computation."""
    nets = _nets(context=context)
    wm = nets.world_model.train()
    tokens, act_tok, _ = _batch(nets, b=6, T=5)
    g = torch.Generator().manual_seed(3)
    rewards, terminated = torch.randn(6, 5, generator=g), torch.randint(0, 2, (6, 5), generator=g)
    mask = torch.ones(6, 5)
    mask[0, :1] = 0  # a padded first step, as the sampler gives at an episode's start
    torch.manual_seed(7)
    out = wm(tokens, act_tok, rewards, terminated, mask)
    out.loss.backward()
    grads = {n: p.grad.clone() for n, p in wm.named_parameters() if p.grad is not None}
    wm.zero_grad(set_to_none=True)
    torch.manual_seed(7)  # the ensemble's row draw
    loss, logs, per_sample = _losses_on_every_pop_call(wm, tokens, act_tok, rewards, terminated, mask)
    loss.backward()
    torch.testing.assert_close(out.loss, loss, rtol=1e-6, atol=1e-6)
    for key, value in logs.items():
        torch.testing.assert_close(out.logs[key], value, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(out.per_sample_loss, per_sample, rtol=1e-6, atol=1e-6)
    want = {n: p.grad for n, p in wm.named_parameters() if p.grad is not None}
    assert grads.keys() == want.keys()
    for name in want:
        torch.testing.assert_close(grads[name], want[name], rtol=1e-5, atol=1e-7, msg=name)


def test_pop_from_skips_the_first_block_states_and_leaves_the_rest_alone():
    from simulus.nn.retnet import RetNet

    torch.manual_seed(0)
    net = RetNet(RetNetConfig(d_model=16, num_layers=2, num_heads=2, dropout=0.0, decay_blocks=(1, 2)), 5, 3)
    x = torch.randn(2, 20, 16)
    full = net(x, pop="blocks").pop  # (2, 5, 3, 16): states S_0..S_4
    part = net(x, pop="blocks", pop_from=2).pop
    assert part.shape == (2, 3, 3, 16)
    torch.testing.assert_close(part, full[:, 2:], rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="pop_from"):
        net(x, pop="blocks", pop_from=5)
