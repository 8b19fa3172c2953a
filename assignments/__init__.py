"""Course assignments for o2p2, one exercise per core idea of the paper (see assignments/README.md).

    python -m assignments.check 1              # check your assignments/ex1_physics.py
    python -m assignments.check 1 --reference  # the same checker on the project's own code: it passes
    python -m assignments.check                # exercises 1-5 and the wiring of 6

Importing this package makes every later import of the project's own modules (the top folder and
assignments/) compile them from their source: no bytecode is read from, or written to, their
``__pycache__``, where a graded file might have planted a forged one for a later run of the grader.
"""
import importlib.machinery
import os
import sys

FRESH = {os.path.dirname(os.path.dirname(os.path.realpath(__file__)))}  # the folders whose modules are compiled from source
FRESH.add(os.path.join(*FRESH, "assignments"))


class FromSource(importlib.machinery.SourceFileLoader):
    def get_code(self, fullname):
        return self.source_to_code(self.get_data(self.path), self.path)


class FreshFinder(importlib.machinery.PathFinder):
    """sys.path's finder, with FromSource as the loader of a module in FRESH."""

    @classmethod
    def find_spec(cls, fullname, path=None, target=None):
        spec = super().find_spec(fullname, path, target)
        if spec is not None and type(spec.loader) is importlib.machinery.SourceFileLoader and \
                os.path.dirname(os.path.realpath(spec.origin)) in FRESH:
            spec.loader = FromSource(fullname, spec.origin)
        return spec


if not any(f is FreshFinder for f in sys.meta_path):
    sys.meta_path.insert(0, FreshFinder)
