"""Errors the CLI turns into one line on stderr and an exit code."""

from __future__ import annotations


class InputError(Exception):
    """Bad input from the user: a file that is missing, malformed or inconsistent. Exit code 2.

    The message is one line that names the file (or flag) and the problem.
    """

    def __init__(self, source: str, problem: str):
        super().__init__(f"{source}: {problem}")
        self.source = source
        self.problem = problem


class SimulationError(Exception):
    """SUMO died or the TraCI connection dropped mid-run. Exit code 3."""
