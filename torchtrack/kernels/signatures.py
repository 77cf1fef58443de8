"""The kernels' C interface, written once: per kernel its arguments in order, each with a name, a
kind and (for arrays) a shape, and the conditions on its sizes. From this table come the ctypes
``argtypes`` (``argtypes``), the string each kernel's C declaration must match
(``c_signature``; the library exports ``<symbol>_signature()``, derived by the compiler from the
declaration, and ``build.load`` compares the two) and the checks every call makes before it
reaches C (``calls.checked``: device, dtype, contiguity, shape and gradient of every array).

Kinds: ``i64`` (int64_t) and ``f64`` (double) scalars; arrays ``const X*`` (read) or ``X*``
(written), X one of ``f32``, ``f64``, ``i64``, ``i32``, ``u8`` or ``T``, the kernel's float type
(the symbol's suffix: ``search_edges_f32`` takes float, ``search_edges_f64`` double). A trailing
``?`` marks an array that may be absent (a null pointer). An array's shape is a tuple of sizes:
integers, or expressions over the kernel's ``i64`` arguments and the wrapper's extra sizes
(``extra``), e.g. ``("S*K", "V", "N", 2)``.
"""
from __future__ import annotations

import ctypes
from dataclasses import dataclass, field

import torch

#: the torch dtypes an array kind accepts (bool is stored as one byte 0/1, as uint8)
DTYPES = {"f32": (torch.float32,), "f64": (torch.float64,), "i64": (torch.int64,), "i32": (torch.int32,),
          "u8": (torch.uint8, torch.bool)}
SCALARS = {"i64": ctypes.c_int64, "f64": ctypes.c_double}
FLOAT_SUFFIX = {torch.float32: "f32", torch.float64: "f64"}


@dataclass(frozen=True)
class Arg:
    """One argument: ``kind`` as in the module docstring; ``shape`` for arrays, None for scalars."""
    name: str
    kind: str
    shape: tuple | None = None

    @property
    def is_array(self) -> bool:
        return self.kind.rstrip("?").endswith("*")

    @property
    def optional(self) -> bool:
        return self.kind.endswith("?")

    @property
    def written(self) -> bool:
        return self.is_array and not self.kind.startswith("const ")

    def element(self, suffix: str) -> str:
        """The element kind of an array (``T`` resolved for the symbol's suffix), or the scalar kind."""
        base = self.kind.rstrip("?").removeprefix("const ").rstrip("*")
        return suffix if base == "T" else base

    def c_kind(self, suffix: str) -> str:
        """As the C side spells it: ``const f32*``, ``i64``, ..."""
        if not self.is_array:
            return self.kind
        return ("" if self.written else "const ") + self.element(suffix) + "*"


@dataclass(frozen=True)
class Kernel:
    """One kernel: ``suffixes`` its symbols (``<name>_<suffix>``); ``args`` in C order;
    ``extra`` sizes the wrapper passes that are no C argument (for shapes only); ``requires``
    conditions on the sizes (Python expressions), each checked before the call."""
    name: str
    suffixes: tuple
    args: tuple
    extra: tuple = ()
    requires: tuple = ()
    sizes: tuple = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "sizes", tuple(a.name for a in self.args if a.kind == "i64") + self.extra)

    def symbol(self, suffix: str) -> str:
        return f"{self.name}_{suffix}"

    def argtypes(self) -> list:
        return [ctypes.c_void_p if a.is_array else SCALARS[a.kind] for a in self.args]

    def c_signature(self, suffix: str) -> str:
        """What ``<symbol>_signature()`` in the library returns for a matching declaration."""
        return f"{self.symbol(suffix)}({', '.join(a.c_kind(suffix) for a in self.args)}) -> void"


def _arrays(kind: str, *specs) -> tuple:
    return tuple(Arg(name, kind, shape) for name, shape in specs)


def _sizes(*names) -> tuple:
    return tuple(Arg(n, "i64") for n in names)


FLOATS = ("f32", "f64")
CAMERAS = _arrays("const T*", ("R", ("V", 3, 3)), ("Tr", ("V", 3)), ("K", ("V", 3, 3)), ("dist", ("V", 5)))

KERNELS = {k.name: k for k in (
    # edges.search_edges: masks of S sequences, their K hypotheses each (B = S K, sequence-major)
    Kernel("search_edges", FLOATS, (
        *_arrays("const T*", ("masks", ("S", "V", "H", "W")), ("uv", ("S*K", "V", "N", 2)),
                 ("normals", ("S*K", "V", "N", 2))),
        *_sizes("S", "K", "V", "N", "H", "W", "window"),
        Arg("disp", "T*", ("S*K", "V", "N")), Arg("found", "u8*", ("S*K", "V", "N"))),
        extra=("B",), requires=("S > 0", "B % S == 0", "window >= 0")),
    # edges.ambiguity_weights
    Kernel("ambiguity_weights", FLOATS, (
        Arg("edgels", "const T*", ("B", "V", "N", 2)), Arg("disp", "const T*", ("B", "V", "N")),
        Arg("sample_part", "const i64*", ("N",)),
        Arg("seg_a", "const T*", ("B", "V", "Sg", 2)), Arg("seg_b", "const T*", ("B", "V", "Sg", 2)),
        Arg("seg_part", "const i64*", ("Sg",)), Arg("seg_valid", "const u8*", ("B", "V", "Sg")),
        *_sizes("B", "V", "N", "Sg"), Arg("chunks", "const i64*", ("C", "L")), *_sizes("C", "L"),
        Arg("reach", "f64"), Arg("nearest", "T*", ("B", "V", "N")), Arg("weight", "T*", ("B", "V", "N")))),
    # contour.SamplePlan.projected: C channels (10, or 17 with the pixel Jacobian's factors)
    Kernel("project_samples", FLOATS, (
        Arg("frames", "const T*", ("B", "P", 4, 4)), *CAMERAS, Arg("part", "const i64*", ("N",)),
        Arg("frustum", "const T*", (16, "nf")), Arg("is_gen", "const T*", ("nf",)),
        Arg("axes", "const T*", (3, "N-nf")), Arg("cos", "const T*", ("N-nf",)), Arg("sin", "const T*", ("N-nf",)),
        *_sizes("B", "P", "V", "N", "nf", "C"),
        Arg("out", "T*", ("C", "B", "V", "N")), Arg("valid", "u8*", ("B", "V", "N")), Arg("threads", "i64")),
        requires=("C in (10, 17)", "0 <= nf <= N")),
    # contour.outline_points
    Kernel("outline_points", FLOATS, (
        Arg("frames", "const T*", ("B", "Pall", 4, 4)), *CAMERAS, Arg("parts", "const i64*", ("P",)),
        Arg("local", "const T*", ("P", "M", 3)), Arg("ell_axes", "const T*", ("P", 3)),
        Arg("cos", "const T*", ("M",)), Arg("sin", "const T*", ("M",)),
        *_sizes("B", "Pall", "P", "V", "M"), Arg("uv", "T*", ("B", "V", "P", "M", 2)))),
    # body.kinematics.forward_kinematics
    Kernel("forward_kinematics", FLOATS, (
        Arg("pose", "const T*", ("B", "D")), Arg("terms", "const T*", (3, "D", 4, 4)),
        Arg("order", "const i64*", ("D",)), Arg("parent", "const i64*", ("D",)), Arg("xi", "const T*", ("D", 6)),
        Arg("part_dof", "const i64*", ("P",)), Arg("rest_frames", "const T*", ("P", 4, 4)),
        Arg("joint_part", "const i64*", ("J",)), Arg("rest_joints", "const T*", ("J", 3)),
        *_sizes("B", "D", "P", "J"),
        Arg("motions", "T*", ("B", "P", 4, 4)), Arg("frames", "T*", ("B", "P", 4, 4)),
        Arg("joints", "T*", ("B", "J", 3)), Arg("twists", "T*", ("B", "D", 6)))),
    # fit.tracker.Tracker.normal_systems (line residual): samples n0 .. n0 + Ni of N
    Kernel("normal_systems", FLOATS, (
        Arg("points", "const T*", (3, "B", "V", "N")), Arg("jtn", "const T*", (3, "B", "V", "N")),
        *_sizes("N", "n0", "Ni"),
        Arg("disp", "const T*", ("B", "V", "Ni")), Arg("weight", "const T*", ("B", "V", "Ni")),
        Arg("twists", "const T*", ("B", "ND", 6)), Arg("ND", "i64"),
        Arg("R", "const T*", ("V", 3, 3)), Arg("Tr", "const T*", ("V", 3)),
        Arg("dofs", "const i64*", ("D",)), Arg("D", "i64"), Arg("moves", "const u8*", ("P", "D")),
        Arg("part", "const i64*", ("Ni",)), Arg("P", "i64"), Arg("member", "const u8*", ("P", "St")),
        *_sizes("St", "B", "V"), Arg("out", "T*", ("B", "St", "D+1", "D+1")), Arg("threads", "i64")),
        requires=("0 <= n0 <= n0 + Ni <= N",)),
    # fit.solver.damped_step
    Kernel("damped_step", FLOATS, (
        Arg("H", "const T*", ("B", "D", "D")), Arg("g", "const T*", ("B", "D")), Arg("theta", "const T*", ("B", "D")),
        Arg("lower", "const T*", ("D",)), Arg("upper", "const T*", ("D",)), *_sizes("B", "D"),
        Arg("stiffness", "f64"), Arg("damping", "f64"), Arg("ridge", "f64"), Arg("delta", "T*", ("B", "D")))),
    # fit.stages.solve_stages: stage s solves columns cols[start[s] .. start[s + 1])
    Kernel("solve_stages", FLOATS, (
        Arg("F", "const T*", ("B", "St", "D+1", "D+1")), Arg("theta", "const T*", ("B", "D")),
        Arg("lower", "const T*", ("D",)), Arg("upper", "const T*", ("D",)), *_sizes("B", "D", "St"),
        Arg("cols", "const i64*", ("Nc",)), Arg("start", "const i64*", ("St+1",)),
        Arg("stiffness", "f64"), Arg("damping", "f64"), Arg("ridge", "f64"), Arg("delta", "T*", ("B", "D"))),
        extra=("Nc",)),
    # fit.tracker.Tracker.edgels: search, shadows (R, Tr, lower) and ambiguity (segments ..) in one loop
    Kernel("edgels", FLOATS, (
        *_arrays("const T*", ("points", (3, "B", "V", "N")), ("jtn", (3, "B", "V", "N")),
                 ("uv", (2, "B", "V", "N")), ("normals", (2, "B", "V", "N"))),
        Arg("valid", "const u8*", ("B", "V", "N")), *_sizes("B", "V", "N", "n0", "Ni"),
        Arg("masks", "const T*", ("S", "V", "H", "W")), *_sizes("S", "H", "W"),
        Arg("origin", "const T*?", ("B", "V", 2)), Arg("window", "i64"),
        Arg("R", "const T*?", ("V", 3, 3)), Arg("Tr", "const T*?", ("V", 3)), Arg("lower", "const u8*?", ("Ni",)),
        Arg("floor_reach", "f64"), Arg("segments", "const i64*?", ("Sg", 2)), Arg("Sg", "i64"),
        Arg("seg_part", "const i64*?", ("Sg",)), Arg("sample_part", "const i64*?", ("Ni",)),
        Arg("chunks", "const i64*?", ("C", "L")), *_sizes("C", "L"), Arg("reach", "f64"),
        Arg("disp", "T*", ("B", "V", "Ni")), Arg("weight", "T*", ("B", "V", "Ni")), Arg("used", "i64*", ("B", "V")),
        Arg("threads", "i64")),
        requires=("S > 0", "B % S == 0", "0 <= n0 <= n0 + Ni <= N", "window >= 0")),
    # fit.tracker.cropped_pyramid: levels 0 .. L - 1 of crops (M, h >> l, w >> l), one after the other
    Kernel("crop_pyramid", ("f32",), (
        Arg("masks", "const u8*", ("M", "H", "W")), *_sizes("M", "H", "W"), Arg("origin", "const i64*", ("M", 2)),
        *_sizes("h", "w", "L"), Arg("out", "T*", ("total",))),
        extra=("total",), requires=("L >= 1", "h >= 0", "w >= 0")),
    # fit.render: the pixel-centre rule's fill and XOR counts (fixed-point outlines, 1/16 px)
    Kernel("fill_outlines", ("u8",), (
        Arg("pts", "const i32*", ("N", "P", "M", 2)), *_sizes("N", "P", "M"), Arg("canvases", "u8*", ("N", "h", "w")),
        *_sizes("h", "w", "ox", "oy"))),
    Kernel("xor_counts", ("u8",), (
        Arg("pts", "const i32*", ("B", "V", "P", "M", 2)), *_sizes("B", "V", "P", "M"),
        Arg("observed", "const u8*", ("S", "V", "H", "W")), *_sizes("S", "H", "W"),
        Arg("area", "const i64*", ("S", "V")),
        Arg("out", "i64*", ("B", "V"))),
        requires=("S > 0", "B % S == 0")),
)}


def symbols() -> list[tuple[Kernel, str]]:
    """Every (kernel, suffix) the library exports."""
    return [(k, s) for k in KERNELS.values() for s in k.suffixes]
