"""How far one env step travels through the code: the project files control passes through during
one CPU ``BimanualEnv.step`` (after a warm-up step), counted with ``sys.setprofile``.

A *stay* is a stretch of execution in one project file (``scenes/``, ``kernels/``,
``bimanual_newton/``, ``train/``) between moves to another: a call into a function of another file
starts one, and so does the return to the caller's file. Code outside the project (Warp, torch,
Newton) is looked through. The reset is counted apart: the calls from outside ``kernels/`` into
``kernels/`` while ``_reset_worlds`` runs, and the kernel files they enter.

    python -m benchmarks.step_walk            # one JSON line
"""

from __future__ import annotations

import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("scenes", "kernels", "bimanual_newton", "train")


def project_file(path: str) -> str | None:
    """``kernels/task.py`` for a file of the project's packages, else None."""
    rel = os.path.relpath(path, ROOT)
    return rel if rel.split(os.sep)[0] in PACKAGES else None


class Walk:
    """Stays and files of the code run between :meth:`start` and :meth:`stop`."""

    def __init__(self):
        self.stays: list[str] = []
        self.reset_calls: list[str] = []
        self._in_reset = 0

    def _enter(self, path: str | None):
        if path is not None and (not self.stays or self.stays[-1] != path):
            self.stays.append(path)

    def __call__(self, frame, event, arg):
        if event not in ("call", "return"):
            return
        here = project_file(frame.f_code.co_filename)
        if event == "call":
            caller = project_file(frame.f_back.f_code.co_filename) if frame.f_back else None
            if frame.f_code.co_name == "_reset_worlds" and here:
                self._in_reset += 1
            elif self._in_reset and here and here.startswith("kernels") and not (caller or "").startswith("kernels"):
                self.reset_calls.append(here)
            self._enter(here)
        else:
            if frame.f_code.co_name == "_reset_worlds" and here:
                self._in_reset -= 1
            back = frame.f_back
            while back is not None and project_file(back.f_code.co_filename) is None:
                back = back.f_back  # looking through library frames to the project's caller
            if here is not None and back is not None:
                self._enter(project_file(back.f_code.co_filename))

    def summary(self) -> dict:
        return {"stays": len(self.stays), "files": len(set(self.stays)), "reset_calls": len(self.reset_calls),
                "reset_files": len(set(self.reset_calls)), "file_order": self.stays,
                "reset_kernel_files": sorted(set(self.reset_calls))}


def main(argv=None):
    import torch

    from bimanual_newton import EnvConfig, make_env

    env = make_env(num_envs=2, device="cpu", config=EnvConfig(seed=0))
    env.reset()
    action = torch.zeros(env.num_envs, env.num_actions)
    env.step(action)  # modules loaded, kernels compiled
    walk = Walk()
    sys.setprofile(walk)
    try:
        env.step(action)
    finally:
        sys.setprofile(None)
    print(json.dumps({"bench": "step_walk", **walk.summary()}))


if __name__ == "__main__":
    main()
