"""Distributed safety filters: per-robot solvers that talk to graph neighbours by messages.

Every method is a class built from one robot's :class:`~cbfmix.core.distributed.view.RobotView`
with the same tick protocol, driven by an in-memory bus in ``cbfmix simulate`` and by Zenoh
in the agent process:

1. ``begin(obs) -> messages``: start a control tick from the robot's own observation;
2. ``phases`` times per iteration, up to K iterations: ``round(inbox) -> messages``;
   ``residual()`` is this robot's stopping measure after each iteration;
3. ``closings`` times (default 1) ``closing(inbox) -> messages``: the last exchanges
   (certification budgets and the settle step's deficits, consensus c);
4. ``finish(inbox) -> LocalResult``: the command and its status.

``expected_senders()`` names the neighbours whose messages the next inbox should hold, so a
transport can stop waiting as soon as they are in (and otherwise at its deadline).

No solver reads another robot's memory: everything it knows arrives in its view, its
observation or its inbox. Messages carry the tick and round; a message from another tick is
ignored.
"""
