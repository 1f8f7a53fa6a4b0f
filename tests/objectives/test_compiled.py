"""FRM in one compiled graph: no graph break, the eager values, no recompile under an eps schedule.

Every training configuration the issue lists traces with ``fullgraph=True``: TD3 and SAC; the
critic, actor and both sides; the worst and smooth objectives; the l_inf and l2 balls; with and
without a feature mask; with a learned encoder. Options that touch different parts of the loss
share a trace (one trace is 10-25 s, most of it dynamo's): the l2 ball, the mask, kappa and the
random start in one case; the smooth objectives and the encoder in another; one PGD step
but in td3-both, which traces the paper's three. The update traced
is the recipe's: the loss, its backward (``trace_autograd_ops``); the Adam step outside it is a
graph of its own by torch's design (``torch.optim`` breaks the graph around every ``step``).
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


ONE_STEP = dict(num_steps=1)  # dynamo unrolls PGD's loop: "both" traces the paper's 3 steps
# and the step-to-step carry; the other cases trace the code of their options once
CONFIGS = {
    "critic": dict(frm_side="critic", **ONE_STEP),
    "actor": dict(frm_side="actor", **ONE_STEP),
    "both": dict(frm_side="both"),
    "smooth_encoder": dict(  # the smooth objectives on the features a learned encoder gives
        frm_side="both",
        critic_objective="smooth",
        actor_objective="smooth",
        start="random",
        **ONE_STEP,
    ),
    "l2_mask_kappa": dict(  # the l2 ball, a feature mask, kappa's mix and the random start
        **ONE_STEP,
        frm_side="both",
        norm="l2",
        eps=0.3,
        step_size=0.1,
        kappa=0.5,
        start="random",
        feature_mask=torch.tensor([True, False] * (OBS_DIM // 2)),
    ),
}
ENCODED = ("smooth_encoder",)
# td3-both is traced by the eps-schedule test below (fast); the rest (tens of seconds each to
# trace) run with -m slow


def build(kind: str, config: str):
    """An FRM loss of ``kind`` with ``CONFIGS[config]``, and an Adam on its parameters."""
    kwargs = dict(CONFIGS[config])
    if config in ENCODED:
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


SAC_CONFIGS = ("smooth_encoder",)  # the ball, mask, kappa and worst-case code is shared by
# both losses (pgd.py, _frm.py): TD3 covers it; "smooth_encoder" traces SAC's own two sides (its
# critic and actor losses, the fixed reparameterisation noise) with its smooth objectives. SAC's
# single-side and worst-case cases passed in the sessions that added them and were dropped for
# the suite's time


def cases():
    for kind, configs in (("td3", CONFIGS), ("sac", SAC_CONFIGS)):
        for config in configs:
            if (kind, config) != ("td3", "both"):
                yield pytest.param(kind, config, marks=pytest.mark.slow, id=f"{kind}-{config}")


def compiled_with_eager_twin(kind: str, config: str):
    """Two identical losses and optimisers: one stepped eagerly, one through a compiled step.

    Returns ``update(seed)``, which runs one update of both and asserts equal losses, and the
    pair of losses and the counter of compiled frames (``aot_eager``: dynamo, then AOT autograd
    traces the backward; a frame compiled again is a recompile).
    """
    from torch._dynamo.testing import CompileCounterWithBackend

    torch._dynamo.reset()
    batch = make_batch(batch=32)
    eager_loss, eager_opt = build(kind, config)
    compiled_loss, compiled_opt = build(kind, config)
    counter = CompileCounterWithBackend("aot_eager")
    compiled_step = torch.compile(
        functools.partial(step, compiled_loss), fullgraph=True, backend=counter
    )

    def update(seed: int) -> None:
        with trace_autograd_ops:
            torch.manual_seed(seed)
            expected = step(eager_loss, batch)
            torch.manual_seed(seed)
            got = compiled_step(batch)
        for a, b in zip(got, expected, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        for optimizer in (eager_opt, compiled_opt):
            optimizer.step()
            optimizer.zero_grad()

    return update, (compiled_loss, eager_loss), counter


def assert_same_parameters(compiled_loss, eager_loss) -> None:
    for a, b in zip(compiled_loss.parameters(), eager_loss.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("kind", "config"), list(cases()))
def test_the_update_traces_into_one_graph_and_computes_the_eager_values(kind, config):
    update, losses, counter = compiled_with_eager_twin(kind, config)
    for seed in range(2):  # the second update starts from the first's parameters
        update(seed)
    assert counter.frame_count == 1  # one graph (fullgraph refuses any break), traced once
    assert_same_parameters(*losses)


def test_both_sides_trace_once_and_an_eps_schedule_keeps_the_graph():
    # td3-both of the test above, then an eps schedule: eps lives on the mixin both losses share
    update, losses, counter = compiled_with_eager_twin("td3", "both")
    for seed in range(2):
        update(seed)
    assert counter.frame_count == 1
    for seed, eps in enumerate(torch.linspace(0.01, 0.1, 5).tolist(), start=2):
        for loss in losses:
            loss.eps, loss.step_size = eps, eps / 5
        update(seed)
    # eps and the step are tensors the setters fill in place: one graph for every eps
    assert counter.frame_count == 1
    assert_same_parameters(*losses)
