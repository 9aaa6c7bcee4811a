"""The paper's theory (Section 3, Appendices D-F), runnable on small problems in seconds.

Modules (imported on demand, so that ``vision-mscp --help`` stays fast):

* :mod:`vision_mscp.theory.problems` - goal-conditioned tabular MDPs (one-hot linear MDPs): a
  deterministic grid maze, a slippery maze, a discretised LQG system (all identifiable,
  Definition 3.1) and the non-identifiable river maze; exact planning and passive-data sampling.
* :mod:`vision_mscp.theory.passive` - Algorithm 4's offline phase: ridge regression of the
  state-state operator (Eq. 14-15), the uncertainty quantifier (Eq. 13), pessimistic value
  iteration over abstract actions (Eq. 16-17); the paper's ``beta`` (Eq. 31) and the coverage
  coefficient behind Corollary 3.4.
* :mod:`vision_mscp.theory.online` - Algorithm 4's online phase (Eq. 8, 18-20), the pure-online
  LSVI-UCB baseline and the regret of Eq. 3.
* :mod:`vision_mscp.theory.experiment` - the regret experiment.
* :mod:`vision_mscp.theory.report` - its figure and tables.
* :mod:`vision_mscp.commands.theory` - ``vision-mscp theory --out DIR``.
"""
