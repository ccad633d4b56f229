"""The analysis behind the committed reports (``reports/``): one module per question.

Run from the repository root as ``.venv/bin/python -m experiments.<module> ...`` (each
module's docstring gives its usage); the shell scripts here run the training grids the
reports name. Not installed with shieldkit: these read run directories and write reports.
"""
