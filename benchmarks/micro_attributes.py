"""Micro-benchmark: the host's cost of an attribute read on a data-oriented object — Taichi's
``ti.data_oriented`` against ``tifusion.fields.oriented.data_oriented`` — and (``--frame``) how
many reads a frame of the full system makes on this machine's path.

Each row: µs per read (median of 5 rounds of 200 000 reads, ``timeit``): ``__class__`` (what
``isinstance`` reads when the type test fails, as in Taichi's template-argument extraction), a
plain attribute, ``isinstance`` against a Taichi type, and a kernel (bound to the instance on
each read). ``--frame`` runs 8 frames of the built-in 160×120 wave (the body tracked) and counts,
at the last frame, the reads of the package's data-oriented classes and those that still go
through Taichi's hook (kernel reads).

Usage: ``python benchmarks/micro_attributes.py [--frame]`` (CPU)
"""

import argparse
import statistics
import sys
import timeit


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frame", action="store_true")
    args = ap.parse_args(argv)
    import taichi as ti

    import tifusion
    from tifusion.fields.oriented import data_oriented

    tifusion.init(arch="cpu")

    def make(decorator):
        @decorator
        class A:
            def __init__(self):
                self.x = ti.field(ti.f32, shape=4)
                self.v = 3

            @ti.kernel
            def k(self):
                for i in self.x:
                    self.x[i] += 1

        return A()

    n = 200_000
    print("| read | ti.data_oriented µs | tifusion data_oriented µs |")
    print("|---|---:|---:|")
    objs = {"taichi": make(ti.data_oriented), "fast": make(data_oriented)}
    for name, expr in (("`__class__`", lambda a: a.__class__), ("plain attribute", lambda a: a.v),
                       ("isinstance(obj, ti.Field)", lambda a: isinstance(a, ti.Field)),
                       ("a kernel", lambda a: a.k)):
        row = []
        for key in ("taichi", "fast"):
            a = objs[key]
            row.append(statistics.median(timeit.repeat(lambda: expr(a), number=n, repeat=5)) / n * 1e6)
        print(f"| {name} | {row[0]:.3f} | {row[1]:.3f} |", flush=True)
    if args.frame:
        import pathlib
        import tempfile

        from tifusion import Config, Reconstructor
        from tifusion.io import open_sequence
        from tifusion.synth.scene import SynthOptions, generate

        seq_path = pathlib.Path(tempfile.mkdtemp(prefix="tifusion_attr_")) / "seq"
        generate(seq_path, SynthOptions(frames=8, width=160, height=120, motion="wave"), progress=False)
        seq = open_sequence(seq_path)
        rec = Reconstructor(Config(), model="builtin", intrinsics=seq.intrinsics, body=True, body_mode="track")
        calls = {"fast": 0, "taichi": 0}

        def prof(frame, event, arg):       # Python-level calls of the two hooks
            if event == "call":
                code = frame.f_code
                if code.co_name == "__getattribute__" and code.co_filename.endswith("oriented.py"):
                    calls["fast"] += 1
                elif code.co_name == "_getattr" and code.co_filename.endswith("kernel_impl.py"):
                    calls["taichi"] += 1

        for i, fr in enumerate(seq.frames()):
            if i == 7:
                sys.setprofile(prof)
            rec.process(fr)
            sys.setprofile(None)
        print(f"one frame of the full system (CPU path, 160x120, body tracked): {calls['fast']} attribute "
              f"reads of the package's data-oriented objects, {calls['taichi']} of them (kernels) through "
              f"Taichi's hook")
    return 0


if __name__ == "__main__":
    sys.exit(main())
