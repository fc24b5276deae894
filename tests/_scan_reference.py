"""Test helpers of the kernel tests (the plain scan reference is
``sureflow_rl.ops.reference.selective_scan_ref``)."""
from __future__ import annotations


def node_names(t):
    """Names of all autograd nodes reachable from ``t.grad_fn`` (which implementation ran)."""
    seen, stack, names = set(), [t.grad_fn], []
    while stack:
        fn = stack.pop()
        if fn is None or fn in seen:
            continue
        seen.add(fn)
        names.append(type(fn).__name__)
        stack.extend(f for f, _ in fn.next_functions)
    return names

