"""See what was learned: rerun recordings, figures and value maps of a run's latent subgoals.

* :mod:`~vision_mscp.viz.worlds`: the ground truth of a level (every state rendered, true positions
  and distances) for our own environments;
* :mod:`~vision_mscp.viz.retrieval`: latent nearest-neighbour retrieval and a NumPy PCA;
* :mod:`~vision_mscp.viz.rollout`: a rollout that records, at every step, both SCPs' predictions,
  their nearest-neighbour states, V(s, g), V(s, w) and r_f (the "SCP chain" for pretrained-only runs);
* :mod:`~vision_mscp.viz.rerun_log`: logging to rerun with a blueprint, and the dataset viewer;
* :mod:`~vision_mscp.viz.figures`: the PNG summary, the MP4 with the subgoal overlay, the value map;
* :mod:`~vision_mscp.commands.viz`: the ``viz``, ``viz-dataset`` and ``value-map`` commands.
"""
