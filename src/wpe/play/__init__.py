"""`wpe play`: drive a world model from the browser, or watch a policy act in it, live.

`wpe.play.session` holds the episode (world model, simulator, policy, record), `wpe.play.server`
serves the page in ``static/`` and carries frames and key events over one websocket.
"""
