"""The memo on Taichi's source-position messages (kernels/taichi/source_positions.py) returns the
text Taichi would have built, node by node, and compile errors still point at the line at fault."""
import pytest
import taichi as ti
from taichi.lang.ast.ast_transformer_utils import ASTTransformerContext

import neural_field_cases  # noqa: F401  (initialises the runtime of this test session)
from kernels.taichi import source_positions


def test_memo_is_installed_by_the_runtime():
    assert source_positions.memoise_source_positions()
    assert hasattr(ASTTransformerContext.get_pos_info, "uncached")


def test_memoised_messages_equal_taichis_own_on_an_unrolled_kernel(monkeypatch):
    memoised = ASTTransformerContext.get_pos_info
    uncached = memoised.uncached
    calls, mismatches = [], []

    def compare(context, node):
        cached_text, fresh_text = memoised(context, node), uncached(context, node)
        calls.append(source_positions.position_key(context, node))
        if cached_text != fresh_text:
            mismatches.append((node.lineno, cached_text, fresh_text))
        return cached_text

    monkeypatch.setattr(ASTTransformerContext, "get_pos_info", compare)
    out = ti.ndarray(ti.f32, (4,))

    @ti.kernel
    def unrolled(x: ti.types.ndarray()):
        for i in range(4):
            total = 0.0
            for k in ti.static(range(6)):  # the body is visited 6 times: memo hits
                if k % 2 == 0:
                    total += ti.cast(k * i, ti.f32)
                else:
                    total -= 0.5 * (
                        k + i)  # a node spanning two lines
            x[i] = total

    unrolled(out)
    assert mismatches == []
    assert len(calls) > 2 * len(set(calls))  # the unrolled body asked again for the same nodes
    expected = [sum(k * i if k % 2 == 0 else -0.5 * (k + i) for k in range(6)) for i in range(4)]
    assert out.to_numpy().tolist() == pytest.approx(expected)


def test_compile_errors_still_name_the_line_at_fault():
    out = ti.ndarray(ti.f32, (2,))

    @ti.kernel
    def broken(x: ti.types.ndarray()):
        for i in range(2):
            x[i] = undefined_name_here * 2.0  # noqa: F821

    with pytest.raises(ti.TaichiNameError) as raised:
        broken(out)
    message = str(raised.value)
    assert __file__ in message and "undefined_name_here" in message and "^" in message
