"""Per-row noise of a served batch: row ``(seed, index)`` gets the chunk an in-process actor draws.

An in-process :class:`~sureflow_rl.modules.SUREFlowActor` after ``seed_noise(seeds)`` draws the
``k``-th chunk of row ``i`` from a generator seeded ``seeds[i]`` that has already drawn ``k``
chunks (:meth:`~sureflow_rl.modules.SUREFlowActor.seed_noise`). A request names each row's stream
by ``noise_seed`` and ``noise_index`` (that ``k``), so the server draws the same numbers with no
state per client: its replies depend on the request only, never on which other rows share the
batch or on which connection sent it. One chunk is ``z`` followed by the ``K`` fresh draws ``z'``
of the ``"renoise"`` refinement (none for Alg. 1's ``"paper"`` refinement), from the same
generator and in the actor's order.

Reaching index ``k`` of a fresh generator replays ``k`` chunks of draws; the generator a row leaves
behind is kept (a bounded LRU keyed by ``(seed, index)``), so a client stepping through its stream
costs one chunk of draws per request. The cache changes no number, only the time.

Examples:
    >>> from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig
    >>> actor = SUREFlowActor(SUREFlowConfig.preset("tiny", use_language=False)).eval()
    >>> noise = RowNoise(actor)
    >>> z, z_refine = noise.draw([NoiseRow("random", 7, 0), NoiseRow("deterministic")])
    >>> z.shape, z_refine is None, bool((z[1] == 0).all())
    (torch.Size([2, 10, 7]), True, True)
    >>> again, _ = noise.draw([NoiseRow("random", 7, 0)])
    >>> torch.equal(again[0], z[0])
    True
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import torch

__all__ = ["MAX_NOISE_INDEX", "NOISE_MODES", "NoiseRow", "RowNoise"]

#: ``"random"``: ``z ~ N(0, I)`` (the paper's inference setting); ``"deterministic"``: ``z = 0``
#: (as the actor under ``ExplorationType.DETERMINISTIC``).
NOISE_MODES = ("random", "deterministic")
#: The largest ``noise_index`` a request may name: reaching it from a fresh generator replays that
#: many chunks of draws (about 0.2 s on one core for the tiny preset), which bounds the work one
#: request can ask for.
MAX_NOISE_INDEX = 100_000


@dataclass(frozen=True)
class NoiseRow:
    """The noise of one row: its mode and, for seeded ``"random"`` rows, its stream position.

    Attributes:
        mode: one of :data:`NOISE_MODES`.
        seed: the row's ``seed_noise`` seed; ``None`` draws from the server's global generator
            (not reproducible).
        index: the chunks the stream has already drawn.
    """

    mode: str = "random"
    seed: int | None = None
    index: int = 0


class RowNoise:
    """Draws the initial (and ``"renoise"`` refinement) noise of every row of a batch.

    Not thread-safe: the server calls it from its one inference thread.

    Args:
        actor: the served actor (its chunk shape, device and refinement settings).
        cache_size: generators kept for the next index of their stream.

    Raises:
        ValueError: the actor draws several candidates per row (``set_sampling(candidates=N)``),
            whose extra noise a request cannot name.
    """

    def __init__(self, actor, cache_size: int = 256) -> None:
        if actor.candidates != 1:
            raise ValueError(
                f"serving draws one candidate per row; the actor has candidates="
                f"{actor.candidates}: call actor.set_sampling(candidates=1)."
            )
        self.actor = actor
        self.cache_size = int(cache_size)
        self._streams: OrderedDict[tuple[int, int], torch.Generator] = OrderedDict()

    @property
    def refine_draws(self) -> int:
        """The ``z'`` chunks one call draws per row after ``z`` (``K`` for ``"renoise"``)."""
        # the actor's own rule: a change of its sampler changes this too
        return self.actor.refine_draws()

    def draw(self, rows: list[NoiseRow]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(z [B, H, A], z' [K, B, H, A] or None)`` for the rows, in order."""
        cfg = self.actor.config
        shape = (cfg.chunk, cfg.action_dim)
        device = self.actor.action_normalizer.loc.device
        k = self.refine_draws
        per_row = [self._row(row, shape, device, 1 + k) for row in rows]
        z = torch.stack([draws[0] for draws in per_row])
        if not k:
            return z, None
        return z, torch.stack([torch.stack([d[j] for d in per_row]) for j in range(1, 1 + k)])

    def _row(self, row: NoiseRow, shape, device, n: int) -> list[torch.Tensor]:
        if row.mode == "deterministic":
            return [torch.zeros(shape, device=device) for _ in range(n)]
        if row.seed is None:
            return [torch.randn(shape, device=device) for _ in range(n)]
        gen = self._stream(row.seed, row.index, shape, device, n)
        # the actor's draw for one row: randn of one chunk's shape from the row's generator
        out = [torch.randn(shape, device=device, generator=gen) for _ in range(n)]
        self._streams[(row.seed, row.index + 1)] = gen
        self._streams.move_to_end((row.seed, row.index + 1))
        while len(self._streams) > self.cache_size:
            self._streams.popitem(last=False)
        return out

    def _stream(self, seed: int, index: int, shape, device, n: int) -> torch.Generator:
        """The generator of ``seed`` after ``index`` chunks of ``n`` draws."""
        gen = self._streams.pop((seed, index), None)
        if gen is not None:
            return gen
        gen = torch.Generator(device=device).manual_seed(seed)
        for _ in range(index * n):
            torch.randn(shape, device=device, generator=gen)  # what one earlier draw consumed
        return gen
