"""`tadpole run`: one job definition, with backends that start its processes.

plan.py        the config (RunConfig), the choices `auto` makes (Plan), resume
checks.py      the refusals of a bad value, in one line, before anything starts
argv.py        each child's command line, from the plan
backend.py     the start/poll/stop protocol every backend implements; the learner watch
local.py       the local backend: children of `tadpole run` on loopback
ray_backend.py the Ray backend: the same processes as Ray actors (`--ray ADDRESS`)
ray_actors.py  its Ray actors: a Process per process of the job, the Registry
ray_fit.py     whether the job's requests fit a Ray cluster, and what is missing (no Ray needed)
resources.py   per-role resource requests and placement lines (no Ray needed)
progress.py    the live bar, or plain lines where the terminal has no width
report.py      the opening and the final lines (the plot: `tadpole.common.plot`)
run.py         the driver: `tadpole run`'s entry point, the same for every backend
"""
