"""Frames on the compute device in reference-counted slots (the keyframe store the ray sampler reads).

A slot lives while something references it (an object's keyframe buffer, the recent-frame window:
`engine.keyframes`), so memory grows with the number of distinct keyframes, not with objects x
keyframes. Arrays: rgb [N, H, W, 3] uint8, depth [N, H, W] float32 metres, instance [N, H, W]
int32, pose [N, 4, 4] float32 camera-to-world (the layout `kernels.taichi.sampler` reads).
"""
import numpy as np
import taichi as ti

from kernels.taichi import runtime


@ti.kernel
def _write_frame(store_rgb: ti.types.ndarray(dtype=ti.u8, ndim=4), store_depth: ti.types.ndarray(dtype=ti.f32, ndim=3),
                 store_instance: ti.types.ndarray(dtype=ti.i32, ndim=3), store_pose: ti.types.ndarray(dtype=ti.f32, ndim=3),
                 slot: ti.i32, rgb: ti.types.ndarray(dtype=ti.u8, ndim=3), depth: ti.types.ndarray(dtype=ti.f32, ndim=2),
                 instance: ti.types.ndarray(dtype=ti.i32, ndim=2), pose: ti.types.ndarray(dtype=ti.f32, ndim=2)):
    for v, u in ti.ndrange(depth.shape[0], depth.shape[1]):
        store_depth[slot, v, u] = depth[v, u]
        store_instance[slot, v, u] = instance[v, u]
        for c in ti.static(range(3)):
            store_rgb[slot, v, u, c] = rgb[v, u, c]
    for i, j in ti.ndrange(4, 4):
        store_pose[slot, i, j] = pose[i, j]


class FrameStore:
    """Frames on the device, in reference-counted slots that are reused once released."""

    def __init__(self, height: int, width: int, capacity: int = 8):
        self.height, self.width = height, width
        self.capacity = 0
        self.refcount = np.zeros(0, np.int64)
        self.frame_index = np.full(0, -1, np.int64)
        self._staged = None
        self._allocate(capacity)

    def _allocate(self, capacity: int) -> None:
        old = None
        if self.capacity:
            old = [array.to_numpy() for array in self.arrays()]
        self.rgb = ti.ndarray(ti.u8, (capacity, self.height, self.width, 3))
        self.depth = ti.ndarray(ti.f32, (capacity, self.height, self.width))
        self.instance = ti.ndarray(ti.i32, (capacity, self.height, self.width))
        self.pose = ti.ndarray(ti.f32, (capacity, 4, 4))
        if old is not None:
            for array, host in zip(self.arrays(), old):
                grown = np.zeros(array.shape, host.dtype)
                grown[: host.shape[0]] = host
                array.from_numpy(grown)
        self.refcount = np.concatenate([self.refcount, np.zeros(capacity - self.capacity, np.int64)])
        self.frame_index = np.concatenate([self.frame_index, np.full(capacity - self.capacity, -1, np.int64)])
        self.capacity = capacity

    def arrays(self):
        return self.rgb, self.depth, self.instance, self.pose

    def add(self, frame_index: int, rgb_u8: np.ndarray, depth: np.ndarray, instance: np.ndarray,
            T_wc: np.ndarray) -> int:
        """Upload one frame; returns its slot with a reference count of 0 (retain it to keep it)."""
        free = np.flatnonzero(self.refcount == 0)
        if free.size == 0:
            self._allocate(max(8, 2 * self.capacity))
            free = np.flatnonzero(self.refcount == 0)
        slot = int(free[0])
        # Staged through device arrays: one copy up that does not wait for the device, where numpy
        # arguments to the kernel would be copied up and back with a wait.
        staged = self._staging()
        for array, host in zip(staged, (rgb_u8, depth, instance, T_wc)):
            runtime.upload(array, host)
        _write_frame(*self.arrays(), slot, *staged)
        self.frame_index[slot] = frame_index
        return slot

    def _staging(self):
        if self._staged is None:
            self._staged = (ti.ndarray(ti.u8, (self.height, self.width, 3)), ti.ndarray(ti.f32, (self.height, self.width)),
                            ti.ndarray(ti.i32, (self.height, self.width)), ti.ndarray(ti.f32, (4, 4)))
        return self._staged

    def retain(self, slot: int) -> None:
        self.refcount[slot] += 1

    def release(self, slot: int) -> None:
        if self.refcount[slot] <= 0:
            raise RuntimeError(f"frame slot {slot} released more often than retained")
        self.refcount[slot] -= 1

    @property
    def live_slots(self) -> int:
        return int(np.count_nonzero(self.refcount > 0))

    @property
    def live_bytes(self) -> int:
        """Bytes held by frames that are still referenced."""
        per_frame = self.height * self.width * (3 + 4 + 4) + 64
        return self.live_slots * per_frame

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"rgb": self.rgb.to_numpy(), "depth": self.depth.to_numpy(), "instance": self.instance.to_numpy(),
                "pose": self.pose.to_numpy(), "refcount": self.refcount.copy(), "frame_index": self.frame_index.copy()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        capacity = int(state["refcount"].shape[0])
        self.capacity, self.refcount, self.frame_index = 0, np.zeros(0, np.int64), np.full(0, -1, np.int64)
        self._allocate(capacity)
        for array, name in zip(self.arrays(), ("rgb", "depth", "instance", "pose")):
            array.from_numpy(state[name])
        self.refcount = state["refcount"].astype(np.int64).copy()
        self.frame_index = state["frame_index"].astype(np.int64).copy()
