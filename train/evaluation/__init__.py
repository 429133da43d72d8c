"""Evaluation by number of blocks x number of required handovers (the paper's Tables I and II).

``rounds``: one round of first episodes and its (objects, handovers) table; ``periodic``: the
trainer's evaluation every few iterations on those rounds and the best policy kept; ``strata``:
fixed-curriculum rounds until every stratum has its episodes, the counts of one policy; ``tables``:
mean ± std over checkpoints, the Markdown/CSV/JSON tables beside the paper's numbers; ``plots``:
bar charts; ``video``: GIF animations of recorded episodes. The command line is
``python -m train.evaluate``.
"""

from .rounds import Round, first_episodes, stratum_table

__all__ = ["Round", "first_episodes", "stratum_table"]
