"""Host-side helpers of the Taichi runtime: uploads that do not wait for the device, device limits."""
import numpy as np
import pytest
import taichi as ti

import neural_field_cases  # noqa: F401  (initialises the runtime of this test session)
from kernels.taichi import runtime


def test_upload_writes_the_array_and_remembers_on_request():
    rng = np.random.default_rng(0)
    slots = ti.ndarray(ti.i32, (3, 4))
    values = ti.ndarray(ti.f32, (5,))
    host_slots = rng.integers(0, 100, (3, 4))
    host_values = rng.normal(size=5)
    runtime.upload(slots, host_slots, remember=True)
    runtime.upload(values, host_values)
    np.testing.assert_array_equal(slots.to_numpy(), host_slots)
    np.testing.assert_array_equal(values.to_numpy(), host_values.astype(np.float32))
    np.testing.assert_array_equal(runtime.uploaded(slots), host_slots)
    assert runtime.uploaded(values) is None
    runtime.upload(slots, host_slots + 1, remember=True)  # the remembered copy follows the array
    np.testing.assert_array_equal(runtime.uploaded(slots), host_slots + 1)
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        runtime.upload(values, np.zeros(4))


def test_cuda_limits_decide_resident_blocks():
    limits = runtime.CudaLimits("card", 132, 227 * 1024, 228 * 1024, 1024, 2048, 32)
    assert limits.resident_blocks(87 * 1024, 64) == 2
    assert limits.resident_blocks(10 * 1024, 64) == 20  # 11 KB each: shared memory decides
    assert limits.resident_blocks(228 * 1024, 64) == 0
    if runtime.current_backend() == "cpu":
        assert runtime.cuda_limits() is None or runtime.cuda_limits().multiprocessors > 0
