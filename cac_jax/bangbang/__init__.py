"""Bang-bang control tasks (the paper's section 4.2): the double integrator (a pure JAX env with
its analytic time-optimal controller), CartPole-v1 datasets, hopper / halfcheetah restricted to the
corners of the action box, and switching metrics.

Submodules: `double_integrator`, `metrics`, `cartpole_data`, `corners` (imported on use: the last
two pull in Gymnasium and the dataset loaders); the experiment's parts: `variants` (agents x
decision rules, seeds trained together), `evaluation` (rollouts scored by the switching metrics),
`tables` and `plots`.
"""
