"""The node's live viewer: an HTTP page and a WebSocket map stream (``gleam-node run --serve``).

stream.py builds the messages (pure), server.py serves them (aiohttp, in the node's event loop, with
gleam_common.http, which gleam-host's dashboard uses too), static/ holds the page.

static/three.module.min.js is three.js r187 (MIT, static/three.LICENSE) from the npm package
``three@0.187.0``, which no longer ships a one-file minified build: its build/three.module.js and
build/three.core.js bundled into one file with ``npm pack three@0.187.0`` and
``esbuild package/build/three.module.js --bundle --minify --format=esm --outfile=three.module.min.js``
(esbuild 0.25 from npm). Shipped in the package so that the page works without internet.
"""
