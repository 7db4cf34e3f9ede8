"""The zenoh edge of the service: queries, session streams, the worker pool, stored models.

The only package that imports zenoh; ``ARCHITECTURE.md`` lists its modules and follows a solve and
a session tick through them.
"""
