"""The operator web console (docs/web-console.md): one page, a JSON API and Server-Sent Events, served
by aiohttp in the campaign's own event loop.

``bind`` parses ``--web [HOST:]PORT`` and holds the bound socket; ``state`` is what the page shows,
read from the journal and the engine's view; ``operator`` is the ``web`` operator (prompts answered in
the browser); ``server`` is the HTTP side, with its token and control checks.
"""
