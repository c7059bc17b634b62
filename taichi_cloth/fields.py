"""Taichi fields allocated, and freed, together.

Taichi 1.7 keeps a field until `ti.reset` unless it lives in a tree of fields that is freed
explicitly, and its CPU runtime crashes (a segmentation fault, not an error) once a process holds
more than 512 trees; every batch of `ti.field(shape=...)` between two kernel launches is a tree.
So a simulator or renderer allocates its fields from one `FieldTree`: one tree, however many
fields, freed by its `close()`.
"""
import numpy as np
import taichi as ti


class FieldTree:
    """Dense fields of one tree. `scalar` and `vector` allocate (with an optional initial value);
    `finalize` makes the tree and uploads the values; `free` frees it, once."""

    def __init__(self):
        self._builder = ti.FieldsBuilder()
        self._values = []  # (field, array) to upload once the tree exists
        self._tree = None
        self._program = None  # the Taichi program the tree belongs to

    def scalar(self, dtype, shape, value=None):
        return self._place(ti.field(dtype), shape, value)

    def vector(self, n: int, dtype, shape, value=None):
        return self._place(ti.Vector.field(n, dtype), shape, value)

    def _place(self, field, shape, value):
        if self._tree is not None:
            raise RuntimeError("FieldTree: a field was added after finalize()")
        shape = (shape,) if isinstance(shape, (int, np.integer)) else tuple(shape)
        self._builder.dense(ti.axes(*range(len(shape))), shape).place(field)
        if value is not None:
            self._values.append((field, value))
        return field

    def finalize(self) -> None:
        self._tree = self._builder.finalize()
        self._program = ti.lang.impl.get_runtime().prog
        for field, value in self._values:
            field.from_numpy(np.ascontiguousarray(value))
        self._values = []

    @property
    def freed(self) -> bool:
        """True once `free` ran, or once Taichi was re-initialised (which frees every field)."""
        return self._tree is None or ti.lang.impl.get_runtime().prog is not self._program

    def check_open(self, owner: str) -> None:
        """A clear error, instead of a crash, for using `owner`'s fields after they were freed."""
        if self.freed:
            raise RuntimeError(f"{owner} is closed: its Taichi fields were freed by close() or by "
                               "ti.init/ti.reset since it was made; make a new one")

    def free(self) -> None:
        """Free the fields; any later use of them is an error of the caller's. Does nothing if they
        are freed already or Taichi has been re-initialised since (which freed them)."""
        if self._tree is not None and ti.lang.impl.get_runtime().prog is self._program:
            self._tree.destroy()
        self._tree = None
