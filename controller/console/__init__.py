"""The operator console in the browser (``shaketable console``).

A ZeroMQ client of the service over the operator protocol (docs/OPERATOR_PROTOCOL.md) with a
web page in front: live plots and a numeric panel, the lifecycle buttons and an abort that
is always on screen, record loading with the feasibility preview, and the history of the
recorded runs with their reports.  It holds nothing the service does not have: the state,
the limits and the paths it shows come from the service's replies and publications.

* :mod:`~controller.console.bridge` -- the protocol clients, each on its own thread;
* :mod:`~controller.console.library` -- records, previews and recordings on the service host;
* :mod:`~controller.console.server` -- the aiohttp application (page, websocket, JSON API);
* :mod:`~controller.console.cli` -- ``shaketable console`` and its security rule;
* :mod:`~controller.console.bench` -- ``shaketable bench console``, latency to the screen;
* :mod:`~controller.console.harness` -- a real service, console and Chromium for the browser
  tests, the bench and :mod:`~controller.console.shots` (the README's screenshots);
* ``static/`` -- the page; ``static/vendor/`` -- uPlot (MIT, see its licence file).
"""
