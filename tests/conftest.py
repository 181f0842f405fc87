"""Session set-up shared by the test files.

Under pytest-xdist (``make test``: ``-n 2``) the controller first fills numba's on-disk cache of the
compiled kernels, running a tiny episode of every compiled path once. Without it, every worker and
every subprocess a test starts on a fresh clone compiles the same kernels again (about 15 s of CPU
each), which on two cores costs minutes. A run without ``-n`` skips this: it compiles on demand.
"""

from __future__ import annotations

import os


def _warm_numba_cache() -> None:
    import torch

    from permqn.common.names import model_path
    from permqn.evaluation.episodes import evaluate_maps
    from permqn.learners import checkpoint_policy
    from permqn.planners import make_baseline
    from permqn.planners.tour import solve_tour

    torch.set_num_threads(1)
    small = (16, 16, 0.2, 1)
    for name in ("frontier", "warnsdorff", "known-map"):
        evaluate_maps(lambda env, n=name: make_baseline(n, env), [], episodes=1, seed=0, random_maps=small,
                      env_kwargs=dict(obs_crop=3, obs_scales=(1,), obs_global=False))
    for name in ("window-es", "cnn-default", "cnn-dqn"):
        env_kwargs, make = checkpoint_policy(model_path(name))
        evaluate_maps(make, [], episodes=2, seed=0, random_maps=small, env_kwargs=env_kwargs)
    solve_tour(torch.zeros(6, 6, dtype=torch.bool).numpy(), (0, 0))


def pytest_configure(config) -> None:
    if getattr(config.option, "numprocesses", None) and not hasattr(config, "workerinput"):
        if not os.environ.get("PERMQN_NO_WARMUP"):
            _warm_numba_cache()


def run_script(path: str, argv: list) -> tuple[int, str, str]:
    """Run ``main(argv)`` of the script at ``path`` (relative to the repository; or of a module, by
    its dotted name) in this process, as its ``__main__`` block does (under
    :func:`permqn.common.errors.cli_errors`): ``(exit code, stdout, stderr)``. For the tests of a script's own behaviour (its arguments, its errors, its output), where
    a new process would only add the seconds of importing torch again."""
    import contextlib
    import importlib.util
    import io
    from pathlib import Path

    from permqn.common.errors import cli_errors

    if path.endswith(".py"):
        file = Path(__file__).resolve().parents[1] / path
        spec = importlib.util.spec_from_file_location(f"_script_{file.stem}", file)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    else:
        module = importlib.import_module(path)
    out, err, rc = io.StringIO(), io.StringIO(), 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            with cli_errors():
                module.main(argv)
        except SystemExit as stop:
            rc = stop.code if isinstance(stop.code, int) else 1
    return rc, out.getvalue(), err.getvalue()
