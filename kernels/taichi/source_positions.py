"""Taichi's kernel frontend builds a source-position message for every AST node it visits, whether
or not an error follows; memoising that message halves the frontend's time.

Taichi 1.7 formats the message (file, line, the source line and a `^^^` hint, wrapped by
`textwrap`) eagerly, and `ti.static` loops visit their body once per unrolled iteration, so the
fused training pass asks for the same messages many times over: the frontend of its kernel set
takes 2.3 s with the memo and 4.3 s without on a 2-core CPU, paid per kernel set in every
process (the offline cache keys on the frontend's output, so a warm cache does not skip it). The message is a pure
function of the node's position, its kind and the source lines it spans, which the memo key
holds, so the text Taichi attaches to errors is unchanged.
"""
from __future__ import annotations

import functools

_MAX_ENTRIES = 200_000
"""The memo is emptied when it reaches this size (a few tens of MB of strings at most)."""

_installed = False


def memoise_source_positions() -> bool:
    """Install the memo on Taichi's AST context class once per process; returns whether it is
    installed (False where this Taichi has no such method: it then runs unchanged)."""
    global _installed
    if _installed:
        return True
    try:
        from taichi.lang.ast.ast_transformer_utils import ASTTransformerContext
    except ImportError:
        return False
    original = getattr(ASTTransformerContext, "get_pos_info", None)
    if original is None:
        return False
    memo: dict[tuple, str] = {}

    @functools.wraps(original)
    def get_pos_info(context, node):
        key = position_key(context, node)
        info = memo.get(key)
        if info is None:
            if len(memo) >= _MAX_ENTRIES:
                memo.clear()
            info = memo[key] = original(context, node)
        return info

    get_pos_info.uncached = original
    ASTTransformerContext.get_pos_info = get_pos_info
    _installed = True
    return True


def position_key(context, node) -> tuple:
    """Everything Taichi's `get_pos_info` reads: the context's file, offsets and function name, the
    node's kind and span, the first line of its body (multi-line statements end their hint there)
    and the source lines of the span."""
    body = getattr(node, "body", None)
    body_line = getattr(body[0], "lineno", None) if isinstance(body, list) and body else None
    end_line = max(node.end_lineno or node.lineno, node.lineno)
    return (context.file, context.lineno_offset, context.indent, context.func.func.__name__,
            type(node).__name__, node.lineno, node.col_offset, node.end_lineno, node.end_col_offset, body_line,
            tuple(context.src[node.lineno - 1:end_line]))
