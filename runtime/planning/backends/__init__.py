"""Planner backends behind one interface (`base.Backend`): Fast Downward and POPF.

A backend turns a `Task` into a sequence of ground steps; it knows nothing about cells. The
planning strategy (`runtime.planning.solve`) decides which backend to call on which task.
"""
