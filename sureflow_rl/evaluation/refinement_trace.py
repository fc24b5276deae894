"""The statistics of every planning call of each evaluation episode (the paper's Fig. 4b).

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
import time
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

__all__ = ["RefinementTrace"]


class RefinementTrace:
    """Records the statistics of every planning call of an evaluation, per env row.

    Every statistic the actor writes under ``tensor_keys.refinement`` is kept per call: the
    refined ``fraction`` (Fig. 4b), the log-variance statistics, ``above_tau``, the candidates'
    ``spread`` and the ``horizon`` a gate chose (:meth:`SUREFlowActor.sample
    <sureflow_rl.modules.SUREFlowActor.sample>`). The wall time of every actor call is
    accumulated too (:attr:`call_time_s`, :attr:`n_calls`): the planning cost.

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
        self.stat_keys = dict(actor._stat_keys())
        self.row_key = actor.noise_row_key
        #: per wave: per call ``(rows [n], {statistic: values [n]})``
        self.waves: list[list[tuple[list[int], dict[str, list[float]]]]] = []
        #: wall time spent in the actor's calls, and how many calls
        self.call_time_s = 0.0
        self.n_calls = 0
        self._handles: list = []
        self._t0 = 0.0

    def __enter__(self) -> RefinementTrace:
        self._handles = [self.actor.register_forward_pre_hook(self._start),
                         self.actor.register_forward_hook(self._record)]
        return self

    def __exit__(self, *exc) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []

    def _start(self, module, args) -> None:
        self._t0 = time.perf_counter()

    def _record(self, module, args, output: TensorDictBase) -> None:
        self.call_time_s += time.perf_counter() - self._t0
        self.n_calls += 1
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
        stats = {name: td.get(key).reshape(-1).tolist() for name, key in self.stat_keys.items()
                 if key in td.keys(include_nested=True)}
        self.waves[-1].append((rows.reshape(-1).tolist(), stats))

    def per_episode(
        self, num_envs: int, episodes: int, lengths: Sequence[int], chunk: int,
        stat: str = "fraction",
    ) -> list[list[float]]:
        """Per episode, statistic ``stat`` of each planning call made while it ran.

        Args:
            num_envs: the evaluation's env copies (rows per wave).
            episodes: the task's episode count.
            lengths: each episode's length (steps): calls after it ended are dropped.
            chunk: the most steps executed between planning calls (``replan_interval`` or the
                chunk length); a call that recorded a smaller ``horizon`` (a gate) executed
                that many.
            stat: a statistic of the actor (``"fraction"``, ``"logvar_mean"``, ``"spread"``...).

        Raises:
            ValueError: fewer waves recorded than the episodes need.
            KeyError: ``stat`` was not recorded.
        """
        return [[c[stat] for c in calls] for calls in self._episodes(num_envs, episodes,
                                                                      lengths, chunk, stat)]

    def calls(
        self, num_envs: int, episodes: int, lengths: Sequence[int], chunk: int
    ) -> list[dict[str, list[float]]]:
        """Per episode, every recorded statistic as a list over its planning calls, plus
        ``"steps"``: the steps executed after each call (the last one cut at the episode's
        end)."""
        out = []
        for calls in self._episodes(num_envs, episodes, lengths, chunk):
            names = calls[0].keys() if calls else self.stat_keys.keys()
            entry = {name: [c[name] for c in calls] for name in names if name != "_steps"}
            entry["steps"] = [c["_steps"] for c in calls]
            out.append(entry)
        return out

    def _episodes(self, num_envs, episodes, lengths, chunk, stat=None):
        out = []
        for i in range(episodes):
            w, k = divmod(i, num_envs)
            if w >= len(self.waves):
                raise ValueError(
                    f"RefinementTrace: episode {i} needs wave {w}, only {len(self.waves)} "
                    "recorded (was the trace open for the whole evaluation of one task?)."
                )
            calls, done, length = [], 0, int(lengths[i])
            for rows, stats in self.waves[w]:
                if k not in rows or done >= length:
                    continue
                j = rows.index(k)
                if stat is not None and stat not in stats:
                    raise KeyError(f"RefinementTrace: statistic {stat!r} was not recorded; "
                                   f"recorded: {sorted(stats)}.")
                call = {name: values[j] for name, values in stats.items()}
                horizon = call.get("horizon", chunk)
                steps = min(int(chunk), int(round(horizon)) if math.isfinite(horizon) else chunk)
                call["_steps"] = min(steps, length - done)
                done += steps
                calls.append(call)
            out.append(calls)
        return out
