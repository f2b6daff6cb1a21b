"""The node's live viewer: an HTTP page and a WebSocket map stream (``gleam-node run --serve``).

stream.py builds the messages (pure), server.py serves them (aiohttp, in the node's event loop),
static/ holds the page and three.js (MIT, vendored from the npm package ``three``; see static/three.LICENSE).
"""
