"""The recipes' shared code: everything ``recipes/`` runs, importable and tested.

``config`` (Hydra composition and checks), ``factories`` (one ``make_*`` per pipeline piece),
``update`` (one gradient step and the non-finite guard), ``transitions`` (n-step, time-outs),
``schedules`` (eps, learning rate, adversary), ``runs`` (a run folder: names, records,
checkpoints, saved networks), ``curves`` (learning curves), ``cli`` (the scripts' parser) and
``report`` (the study's results page).
"""
