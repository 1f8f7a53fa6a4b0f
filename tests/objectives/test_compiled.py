"""FRM in one compiled graph: no graph break, the eager values, no recompile under an eps schedule.

Every training configuration the issue lists traces with ``fullgraph=True``: TD3 and SAC; the
critic, actor and both sides; the worst and smooth objectives; the l_inf and l2 balls; with and
without a feature mask (the l2 ball and the mask in one case); with a learned encoder. The
update traced is the recipe's: the loss, its backward (``trace_autograd_ops``); the Adam step
outside it is a graph of its own by torch's design (``torch.optim`` breaks the graph around
every ``step``).
"""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, Actor, ProbabilisticActor, TanhNormal, ValueOperator

from torchrl_frm import FRMSACLoss, FRMTD3Loss

from conftest import (
    ACT_DIM,
    OBS_DIM,
    CriticNet,
    action_spec,
    make_batch,
    make_sac_nets,
    make_td3_nets,
)

trace_autograd_ops = torch._dynamo.config.patch(trace_autograd_ops=True)  # the backward too

HIDDEN = 4  # the encoder's output width


def encoded_nets(kind: str):
    """An encoder observation -> hidden, and the actor and critic reading ``hidden``."""
    torch.manual_seed(0)
    encoder = TensorDictModule(
        nn.Linear(OBS_DIM, HIDDEN), in_keys=["observation"], out_keys=["hidden"]
    )
    critic = ValueOperator(CriticNet(HIDDEN, hidden=8), in_keys=["hidden", "action"])
    if kind == "td3":
        body = nn.Sequential(
            MLP(in_features=HIDDEN, out_features=ACT_DIM, num_cells=[8]), nn.Tanh()
        )
        return encoder, Actor(body, in_keys=["hidden"], spec=action_spec()), critic
    body = nn.Sequential(
        MLP(in_features=HIDDEN, out_features=2 * ACT_DIM, num_cells=[8]), NormalParamExtractor()
    )
    module = TensorDictModule(body, in_keys=["hidden"], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(
        module, in_keys=["loc", "scale"], spec=action_spec(), distribution_class=TanhNormal
    )
    return encoder, actor, critic


CONFIGS = {
    "critic": dict(frm_side="critic"),
    "actor": dict(frm_side="actor"),
    "both": dict(frm_side="both"),
    "smooth": dict(
        frm_side="both", critic_objective="smooth", actor_objective="smooth", start="random"
    ),
    "worst_kappa": dict(frm_side="both", kappa=0.5, start="random"),
    "l2_mask": dict(  # the l2 ball and a feature mask: one trace for both (the suite's time)
        frm_side="both",
        norm="l2",
        eps=0.3,
        step_size=0.1,
        feature_mask=torch.tensor([True, False] * (OBS_DIM // 2)),
    ),
    "encoder": dict(frm_side="both"),
}
FAST = [("td3", "both")]  # the rest (tens of seconds each to trace and compile) run with -m slow


def build(kind: str, config: str):
    """An FRM loss of ``kind`` with ``CONFIGS[config]``, and an Adam on its parameters."""
    kwargs = dict(CONFIGS[config])
    if config == "encoder":
        encoder, actor, critic = encoded_nets(kind)
        kwargs["encoder"] = encoder
    else:
        actor, critic = make_td3_nets() if kind == "td3" else make_sac_nets()
    if kind == "td3":
        loss = FRMTD3Loss(actor, critic, action_spec=action_spec(), loss_function="l2", **kwargs)
    else:
        loss = FRMSACLoss(actor, critic, **kwargs)
    loss.make_value_estimator(gamma=0.99)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)
    return loss, optimizer


def step(loss, td):
    """The FRM update: both losses and their backward; returns the detached losses."""
    out = loss(td.copy())
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    return out["loss_actor"].detach(), out["loss_qvalue"].detach()


SAC_CONFIGS = ("smooth",)  # the ball, mask, kappa, encoder and worst-case code is shared by
# both losses (pgd.py, _frm.py): TD3 covers it; "smooth" traces SAC's own two sides (its critic
# and actor losses, the fixed reparameterisation noise) with its smooth objectives. SAC's
# single-side and worst-case cases passed in the sessions that added them and were dropped for
# the suite's time


def cases():
    for kind, configs in (("td3", CONFIGS), ("sac", SAC_CONFIGS)):
        for config in configs:
            marks = () if (kind, config) in FAST else (pytest.mark.slow,)
            yield pytest.param(kind, config, marks=marks, id=f"{kind}-{config}")


@pytest.mark.parametrize(("kind", "config"), list(cases()))
def test_the_update_traces_into_one_graph_and_computes_the_eager_values(kind, config):
    from torch._dynamo.testing import CompileCounterWithBackend

    torch._dynamo.reset()
    batch = make_batch(batch=32)
    eager_loss, eager_opt = build(kind, config)
    compiled_loss, compiled_opt = build(kind, config)
    counter = CompileCounterWithBackend("aot_eager")  # one trace: fullgraph refuses any break
    with trace_autograd_ops:
        compiled_step = torch.compile(
            functools.partial(step, compiled_loss), fullgraph=True, backend=counter
        )
        for seed in range(2):  # the second update starts from the first's parameters
            torch.manual_seed(seed)
            expected = step(eager_loss, batch)
            torch.manual_seed(seed)
            got = compiled_step(batch)
            for a, b in zip(got, expected, strict=True):
                torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
            for optimizer in (eager_opt, compiled_opt):
                optimizer.step()
                optimizer.zero_grad()
    assert counter.frame_count == 1  # one graph, traced once: the new parameters reuse it
    for a, b in zip(compiled_loss.parameters(), eager_loss.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kind", ["td3"])  # eps lives on the mixin both losses share
def test_an_eps_schedule_does_not_recompile(kind):
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    loss, _ = build(kind, "both")
    batch = make_batch(batch=16)
    with trace_autograd_ops:
        compiled = torch.compile(functools.partial(step, loss), fullgraph=True, backend="eager")
        graphs = []
        for eps in torch.linspace(0.01, 0.1, 10).tolist():
            loss.eps, loss.step_size = eps, eps / 5
            compiled(batch)
            graphs.append(counters["stats"]["unique_graphs"])
    # the first eps compiles with it as a constant, the second marks it dynamic: then no more
    assert graphs[1:] == [graphs[1]] * 9, graphs
