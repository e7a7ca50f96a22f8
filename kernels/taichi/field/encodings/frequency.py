"""The frequency (vMAP positional) encoding: [u, sin(2^k pi u), cos(2^k pi u) for k < F] per axis,
u = M x + c in the object's fixed encoding frame [M | c] (kernels/spec.py). The frame is not
trained. Float64 twin: `kernels.reference.encoding.frequency_embedding`."""
import taichi as ti

from kernels.spec import ModelSpec
from kernels.taichi.field.encodings.base import Encoding


class FrequencyEncoding(Encoding):
    name = "frequency"

    def __init__(self, spec: ModelSpec, dt):
        super().__init__(spec, dt)
        width = spec.embedding_width
        frequencies = spec.frequencies
        zero = 0.0

        @ti.func
        def embed(frame: ti.template(), slot, x):
            """[u, sin(2^k pi u), cos(2^k pi u)] with u = M x + c, frame row = [M | c] (kernels/spec.py)."""
            emb = ti.Vector([zero] * width, dt=dt)
            # pi in dt: a float literal is an f32 constant even in f64 kernels (~1e-7 off).
            pi = ti.acos(ti.cast(-1.0, dt))
            for a in ti.static(range(3)):
                u = (frame[slot, 4 * a] * x[0] + frame[slot, 4 * a + 1] * x[1] + frame[slot, 4 * a + 2] * x[2]
                     + frame[slot, 4 * a + 3])
                emb[a] = u
                for k in ti.static(range(frequencies)):
                    angle = ti.static(2.0**k) * pi * u
                    emb[3 + 6 * k + a] = ti.sin(angle)
                    emb[6 + 6 * k + a] = ti.cos(angle)
            return emb

        @ti.func
        def backward(grad_frame: ti.template(), slot, x, d_emb):
            pass  # the frame is a fixed transform, not a trained parameter

        self.embed, self.backward = embed, backward
