"""What the replay buffer stores: n-step returns and time-outs as terminal transitions."""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.envs.transforms import MultiStepTransform


class NStepReturns:
    """n-step transitions of collected ``[envs, time]`` batches, ready for the replay buffer.

    TorchRL's ``MultiStepTransform`` writes the discounted n-step reward, the state n steps
    ahead (or where the episode ended, if sooner) and ``steps_to_next_obs``, which the TD0
    value estimator turns into ``gamma ** steps``. It leaves the end flags at their values of
    step ``t``, though, so a window that runs into a crash would bootstrap from the terminal
    state; here the ``("next", "terminated")`` / ``"done"`` / ``"truncated"`` of each
    transition are those of the window's last step. The last ``n_steps`` frames of each batch
    are held back until the next batch arrives.
    """

    END_KEYS = ("done", "terminated", "truncated")

    def __init__(self, n_steps: int, gamma: float) -> None:
        self.transform = MultiStepTransform(n_steps, gamma)

    def transitions(self, batch: TensorDictBase) -> TensorDictBase | None:
        """The n-step transitions that ``batch`` completes (None until enough frames arrived)."""
        batch = batch.clone(False)
        nxt = batch.get("next").clone(False)
        for key in self.END_KEYS:
            if key in nxt.keys():
                nxt.set(f"{key}_at_window_end", nxt.get(key).clone())
        batch.set("next", nxt)
        out = self.transform.inv(batch)
        if out is None:
            return None
        for key in self.END_KEYS:
            if ("next", f"{key}_at_window_end") in out.keys(True):
                out.set(("next", key), out.get(("next", f"{key}_at_window_end")))
                del out["next", f"{key}_at_window_end"]
        return out


def timeout_as_terminal(batch: TensorDictBase) -> TensorDictBase:
    """A copy of ``batch`` with ``("next", "terminated")`` also set where time ran out.

    The driving task is to arrive within the time budget, and the observation holds the time
    left, so a time-out ends the task: the TD target then does not bootstrap the unfinished
    route (CAT's choice). Without it a time-out is a truncation and the target bootstraps
    beyond the budget, into states with no time left that no transition starts from.
    """
    terminated = batch["next", "terminated"] | batch["next", "truncated"]
    return batch.clone(recurse=False).set(("next", "terminated"), terminated)


def make_n_step(cfg: dict) -> NStepReturns | None:
    """`NStepReturns` when ``replay_buffer.n_steps > 1`` (None: one-step TD)."""
    n_steps = cfg["replay_buffer"]["n_steps"]
    if n_steps == 1:
        return None
    return NStepReturns(n_steps, cfg["optim"]["gamma"])
