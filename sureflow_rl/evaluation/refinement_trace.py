"""Refinement activation per planning call of each evaluation episode (the paper's Fig. 4b).

:meth:`SUREFlowActor.refinement_summary` averages the refined fraction over a whole evaluation;
the activation *over the horizon* needs it per planning call and per episode. TorchRL's
``MultiStepActorWrapper`` calls the actor on a filtered copy of the rows that re-plan and keeps
only the action chunk of its output, so the statistics never reach the rollout: a forward hook on
the actor records them instead, with the row index the evaluation harness writes at the actor's
``noise_row_key`` (:func:`~sureflow_rl.evaluation.evaluate` with ``noise="random"``).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig
    >>> cfg = SUREFlowConfig.preset("tiny", use_language=False, cameras=(), state_dim=3,
    ...                             action_dim=2)
    >>> actor = SUREFlowActor(cfg)
    >>> td = TensorDict({("observation", "state"): torch.zeros(2, 3), "noise_row": torch.arange(2),
    ...                  "is_init": torch.ones(2, 1, dtype=torch.bool)}, batch_size=[2])
    >>> with RefinementTrace(actor) as trace:
    ...     _ = actor(td)
    >>> trace.per_episode(num_envs=2, episodes=2, lengths=[5, 5], chunk=10) == [
    ...     [float(f)] for f in td["refinement", "fraction"]]
    True
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

__all__ = ["RefinementTrace"]


class RefinementTrace:
    """Records the refined fraction of every planning call of an evaluation, per env row.

    Use as a context manager around :func:`~sureflow_rl.evaluation.evaluate` of **one task**
    (waves of ``num_envs`` rows, episode ``w * num_envs + k`` on row ``k`` of wave ``w``); a wave
    starts at a call where every row is at its first step (``is_init``).

    Args:
        actor: a :class:`~sureflow_rl.modules.SUREFlowActor`.
        init_key: the episode-start flag the evaluation env writes.
    """

    def __init__(self, actor, init_key: str = "is_init") -> None:
        self.actor = actor
        self.init_key = init_key
        self.fraction_key = actor._stat_keys()["fraction"]
        self.row_key = actor.noise_row_key
        #: per wave: per call ``(rows [n], fractions [n])``
        self.waves: list[list[tuple[list[int], list[float]]]] = []
        self._handle = None

    def __enter__(self) -> RefinementTrace:
        self._handle = self.actor.register_forward_hook(self._record)
        return self

    def __exit__(self, *exc) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle = None

    def _record(self, module, args, output: TensorDictBase) -> None:
        td = output
        rows = td.get(self.row_key, None)
        if rows is None:
            raise KeyError(
                f"RefinementTrace: the actor's input has no {self.row_key!r} entry (the row index "
                "evaluate() writes with noise='random'): rows cannot be told apart."
            )
        init = td.get(self.init_key, None)
        if not self.waves or (init is not None and bool(torch.as_tensor(init).all())):
            self.waves.append([])
        fractions = td.get(self.fraction_key).reshape(-1).tolist()
        self.waves[-1].append((rows.reshape(-1).tolist(), fractions))

    def per_episode(
        self, num_envs: int, episodes: int, lengths: Sequence[int], chunk: int
    ) -> list[list[float]]:
        """Per episode, the refined fraction of each planning call made while it ran.

        Args:
            num_envs: the evaluation's env copies (rows per wave).
            episodes: the task's episode count.
            lengths: each episode's length (steps): calls after it ended are dropped.
            chunk: steps between planning calls (``replan_interval`` or the chunk length).

        Raises:
            ValueError: fewer waves recorded than the episodes need.
        """
        out: list[list[float]] = []
        for i in range(episodes):
            w, k = divmod(i, num_envs)
            if w >= len(self.waves):
                raise ValueError(
                    f"RefinementTrace: episode {i} needs wave {w}, only {len(self.waves)} "
                    "recorded (was the trace open for the whole evaluation of one task?)."
                )
            calls = [f[r.index(k)] for r, f in self.waves[w] if k in r]
            out.append(calls[: math.ceil(int(lengths[i]) / chunk)])
        return out
