"""Serving a policy to robot computers over openpi's websocket protocol (`tau0 serve`).

    protocol   the msgpack-numpy wire format; the request mapping (ServeConfig) and its checks
    server     PolicyServer: asyncio websockets server, one policy per connection, one lock
    client     RemotePolicy: the policy interface over the wire (`tau0 eval --set variants=remote`)

docs/deployment.md describes the protocol and how a robot client connects.
"""
