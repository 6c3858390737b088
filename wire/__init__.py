"""The wire: what crosses between processes, and how (SPEC §5).

    messages    the msgpack message types, encode/decode, their checks (WireError with a reason)
    fields      the field-level codec: raw arrays, checked scalars, the rejection reasons
    keys        the Zenoh key expressions of a run
    transport   Zenoh sessions: endpoints, TLS, user/password, shared memory
    batches     a sampled [K, B] batch and its shared-memory layout
    shards      which members a learner shard owns; splitting and joining weights
    audit       the delivery audit log (what was stored, acknowledged, sent twice)
Imports common/ and policy/ only; highway/ and evaluation/ never import it.
"""
