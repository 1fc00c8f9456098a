"""What the protocol replays: the paper's four schemes and, beyond the paper, variants named in a small
mini-language (``SCHEME_k<K>``, ``SCHEME_lean[<N>][_r<M>][_b<B>]``), each parsed once into a :class:`Run`."""

from __future__ import annotations

import re
from dataclasses import dataclass

from mrslam.config import Config
from mrslam.keyframes import payload_of
from mrslam.query import FULL, Payload
from place_recognition.dii import SCHEMES
from place_recognition.schemes import scheme_of

#: the paper's schemes run with the paper's full query (Table II); beyond the paper, variants named
#: SCHEME_k<K> (top-K partial responses) or SCHEME_lean[<N>][_r<M>][_b<B>] (the lean full query of at most N
#: features with depth, N = 0: all of them; no N: the configured count; _r<M>: its second round after a
#: rejection with at least M inliers, 0: none; _b<B>: a byte budget of B bytes per add-query, 0: none; absent:
#: the configured ones), e.g. dii_k2, dii_lean, dii_lean400, dii_lean_b0, centralized_lean
VARIANT_EXAMPLES = ("dii_k2", "dii_k4", "dii_lean", "dii_lean0", "dii_lean400", "dii_lean800", "dii_lean_r0",
                    "dii_lean_b0", "dii_lean_b39000", "centralized_lean")

_VARIANT = re.compile(r"(dii|centralized|query_all_gv1|query_all)_(k(\d+)|lean(\d*)(?:_r(\d+))?(?:_b(\d+))?)")


@dataclass(frozen=True)
class Run:
    """One replay of a trial: its name (a scheme or a variant), the scheme, the full query's payload, the
    partial responses' top-K (None: the configured one) and the byte budget per add-query (0: none, None: the
    configured one)."""

    name: str
    scheme: str
    payload: Payload
    top_k: int | None = None
    budget: int | None = 0  # None: the configuration's

    @property
    def verified(self) -> bool:
        """query_all sends the full query to all n-1 robots whatever they answer, so its bytes do not depend
        on verification: it is replayed without verifying (and has no recall, no back end)."""
        return scheme_of(self.scheme).bytes_follow_verification


def scheme_run(scheme: str) -> Run:
    """A paper scheme with the paper's full query."""
    return Run(scheme, scheme, FULL)


def parse_variant(name: str, cfg: Config) -> Run:
    """The replay of a variant name (:data:`VARIANT_EXAMPLES`); ValueError for an unknown one."""
    m = _VARIANT.fullmatch(name)
    if not m:
        raise ValueError(f"unknown variant {name!r} (SCHEME_k<K> or SCHEME_lean[<N>][_r<M>][_b<B>], e.g. "
                         f"{', '.join(VARIANT_EXAMPLES)})")
    if m.group(3):
        return Run(name, m.group(1), FULL, top_k=int(m.group(3)))
    n = int(m.group(4)) if m.group(4) else None
    second = int(m.group(5)) if m.group(5) is not None else None
    budget = int(m.group(6)) if m.group(6) is not None else None  # (None: the configuration's)
    return Run(name, m.group(1), payload_of(cfg, kind="lean", features=n, second_round=second), budget=budget)


def runs_of(schemes: tuple[str, ...], variants: tuple[str, ...], cfg: Config) -> list[Run]:
    """A trial's replays: the schemes, then the variants, in the order given."""
    return [scheme_run(s) for s in schemes] + [parse_variant(v, cfg) for v in variants]


__all__ = ["SCHEMES", "VARIANT_EXAMPLES", "Run", "parse_variant", "runs_of", "scheme_run"]
