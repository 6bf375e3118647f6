"""Every method `curripo run` knows, one module each behind one interface: ``run(Setting) -> dict`` (the
method's part of the results JSON: per-user G and what it served, the G table and competence of its policies,
env steps, training time). :data:`REGISTRY` is the one list of methods: the CLI's help and checks, the runner's
dispatch and the report's tables and labels all read it. Light to import: a method's module (torch and all)
is imported when it runs.

A new method (VPL, CPL, IPL: issue 20) is a module here and one :class:`Method` entry; what the service needs to
serve one is in docs/decisions.md."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from ..traversal import SERVICE_TRAVERSAL_DEFAULTS
from .common import Setting

__all__ = ["METHODS", "REGISTRY", "Method", "Setting", "get_method"]


@dataclass(frozen=True)
class Method:
    name: str
    label: str
    """its name in the report's tables (the paper's)."""
    table: Literal["main", "ablation", "variant", "analysis"]
    """where the report shows it: the paper's Table 1/2 columns, the ablations' (Tables 7/8), beside CurriPO in
    those (a variant of it), or apart (its own shape)."""
    module: str
    """the module of this package whose ``run(Setting) -> dict`` runs it."""
    params: Mapping[str, Any] = field(default_factory=dict)
    """the method's own fixed settings, handed to it as ``Setting.params`` (a traversal method's TraversalConfig
    fields; RM's RND coefficient)."""
    traversal: bool = False
    """a traversal method: takes TraversalConfig overrides (--set)."""
    follows: bool = True
    """whether its reward models can follow the policies (--follow)."""
    needs: str | None = None
    """a method whose results this one reads (same setting, run first)."""
    ensemble: bool = True
    """whether it reads an ensemble bank (--bank ensemble=K); VPL, CPL and IPL learn from the labels themselves."""
    budget: tuple[str, ...] = ()
    """RunProfile fields only this method reads (VPL's steps)."""

    def run(self, s: Setting) -> dict:
        return importlib.import_module(f"{__name__}.{self.module}").run(s)


def _traversal(name: str, label: str, table: Literal["main", "ablation", "variant"], **fields: Any) -> Method:
    return Method(name, label, table, "traversal", params=fields, traversal=True)


REGISTRY: dict[str, Method] = {
    m.name: m
    for m in (
        Method("rm", "RM", "main", "rm", params={"rnd_coef": 0.0}),
        Method("rm-rnd", "RM+RND", "main", "rm", params={"rnd_coef": 1.0}),
        Method("vpl", "VPL", "main", "vpl", follows=False, ensemble=False, budget=("vpl_steps",)),
        Method("cpl", "CPL", "main", "cpl", follows=False, ensemble=False, budget=("cpl_bc_steps", "cpl_steps")),
        Method("ipl", "IPL", "main", "ipl", follows=False, ensemble=False, budget=("ipl_steps",)),
        _traversal("curripo", "CurriPO", "main"),
        # what a user of the service gets (its rule fields and bank reading), at the profile's budgets
        _traversal("curripo-service", "CurriPO (service)", "variant", **SERVICE_TRAVERSAL_DEFAULTS),
        _traversal("chain", "Chain", "ablation", branch=False),
        _traversal("no-reuse", "No reuse", "ablation", q=0),
        _traversal("no-kl", "No KL", "ablation", beta=0.0),
        Method("random-order", "Random order", "analysis", "random_order", follows=False, needs="curripo"),
    )
}
METHODS: tuple[str, ...] = tuple(REGISTRY)


def get_method(name: str) -> Method:
    """The registered method ``name``; ValueError naming every method otherwise."""
    if name not in REGISTRY:
        raise ValueError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    return REGISTRY[name]
