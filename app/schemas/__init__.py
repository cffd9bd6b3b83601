"""The API's contracts: request bodies (Create/Update) and answers (Public) per resource.

Routes declare these as their bodies and return types, so ``/openapi.json`` documents what
each endpoint takes and gives; the tablet app is built on them (DESIGN.md, "The fleet
server"). A Public model lists what a client may see: a stored column it does not name (a
key hash, a password hash) never leaves the server.
"""
