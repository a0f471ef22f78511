"""What each ``pipkit`` command does with its composed config, one module per command.

:mod:`pipkit.cli` parses the command line and dispatches here:

- :mod:`~pipkit.commands.train`, :mod:`~pipkit.commands.evaluate` (``pipkit eval``),
  :mod:`~pipkit.commands.predict`, :mod:`~pipkit.commands.viz`, :mod:`~pipkit.commands.data`
  (``synth``, ``prepare``), :mod:`~pipkit.commands.bench`, :mod:`~pipkit.commands.report`
  (``report``, ``list``);
- the tools: :mod:`~pipkit.commands.anchors`, :mod:`~pipkit.commands.diagnose_agents`,
  :mod:`~pipkit.commands.diagnose_map`, :mod:`~pipkit.commands.val_curve`;
- shared by them: :mod:`~pipkit.commands.build` (data module, Lightning module, trainer from a config),
  :mod:`~pipkit.commands.checkpoint` (finding and loading a checkpoint, its post-processing),
  :mod:`~pipkit.commands.preflight` (checks run before any work) and :mod:`~pipkit.commands.common`.

Every module imports its heavy dependencies (torch, Lightning) inside the functions, so that a
mistake is reported before they load.
"""
