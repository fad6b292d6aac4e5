"""`regress --ray`: the cases run on a local Ray instance and give the same numbers as local processes.

Ray is an optional extra (`pip install 'tsdit-sumo[ray]'`); without it this test skips."""

import pytest
from test_regress import numbers, write_suite  # the sibling test module (pytest puts this folder on sys.path)

from bridge.regress import regress

ray = pytest.importorskip("ray", reason="ray is not installed (optional extra 'ray')")


def test_regress_on_a_local_ray_instance_matches_local_processes(tmp_path):
    suite = write_suite(tmp_path / "suite")
    code_local, local = regress(suite, tmp_path / "local", update_baseline=True, jobs=2)
    try:
        code_ray, on_ray = regress(suite, tmp_path / "ray", jobs=2, ray_address="local")
    finally:
        ray.shutdown()
    assert code_local == 0 and code_ray == 0
    assert numbers(on_ray) == numbers(local)
