"""Learning-curve figures from run folders, in the paper's style: mean test success with its standard error.

A curve is one *group* of runs: the runs of one task and strategy whose settings are the same, so that they differ
only by their seed. A run's settings are its config.json (every default filled in) less what says nothing about how
it learns (`IGNORED_SETTINGS`: the seed, where it was written, threads and device, and how long it may go). Runs of
the same task and strategy with different settings are separate curves, never averaged, unless `merge_settings`
says to (then the curve says which settings it averaged over); runs of different tasks are drawn in separate
panels, one per task, never in one curve.

Each curve is the mean across its runs at the env steps every one of them reached, and its band is the standard
error of that mean (sample standard deviation / sqrt(runs)), as in Fig. 3 of the paper ("the solid line indicates
the average success rate and the shaded area is the standard error over 5 different random seeds"). A curve counts
its distinct seeds. Two runs of one group with the same seed are refused, naming both folders: they are a copy or a
rerun of one experiment, and averaging both would count that seed twice and understate the error; keeping one of
them silently (the longer, say) would hide that the folders disagree, so the user chooses which to pass.

The modules: `grouping` reads a run folder into a `Run` and groups runs into what a curve averages, with the
curves' labels; `curves` averages them into `Curve`s and describes each; `figure` draws and writes the figure with
matplotlib (`plot_curves`). Only `figure` imports matplotlib, and only when it draws.

A caller that knows which runs make a curve (an experiment grid: a strategy and a named variant of its settings,
experiment/figures.py) groups them itself and names the curve: `labelled_curves` takes the runs by label, averages them
per task the same way, and `draw_curves` keeps the caller's order of panels and one colour per label across panels;
`save_figure` writes a figure in several formats at once (PNG to look at, PDF for a paper).
"""
