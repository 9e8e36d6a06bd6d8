"""The controller's parts as TensorDictModules: Selectors, Evaluators, internal agents (stacked SAC, ProxSuite QP),
external agents (goal-conditioned SAC, expert trajectories) and the :class:`HierarchicalController` that runs them
for N environments at once. Import from the submodules (``cgraph_trl.modules.selector`` ...): the QP agent pulls in
ProxSuite, which a Selector-only user should not have to load."""
