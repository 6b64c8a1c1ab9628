"""The live view: a Foxglove WebSocket server that bridges a running cell's Zenoh traffic.

`topics` and `interest` name the channels and who watches them; `scene`, `picture` and `bridge`
turn protocol messages into Foxglove messages (pure: no sockets, no sessions); `server` is the
shell with the foxglove-sdk server and the Zenoh subscriptions; `services` the viewer's calls.
"""
