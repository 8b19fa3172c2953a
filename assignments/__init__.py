"""Course assignments for o2p2, one exercise per core idea of the paper (see assignments/README.md).

    python -m assignments.check 1              # check your assignments/ex1_physics.py
    python -m assignments.check 1 --reference  # the same checker on the project's own code: it passes
    python -m assignments.check                # exercises 1-5 and the wiring of 6
"""
