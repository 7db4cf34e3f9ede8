# A zenoh router, the IK service behind it, and a sample client:
#   docker compose -f docker/compose.yaml up --build
# The router is zenoh's Python package in router mode (no router binary); the service and the
# client connect to it. Scale the service (--scale ik-service=2): each query still gets one answer.
# No authentication and no access control: the router listens on all interfaces of the compose
# network and is published on the host's loopback only. For anything reachable by others use the
# secure profile, docker/compose.secure.yaml (mutual TLS and an access control list; SECURITY.md).
services:
  router:
    build: {context: .., dockerfile: docker/Dockerfile}
    image: ik-service
    entrypoint: ["python", "-m", "ik_client.router"]
    command: ["--listen", "tcp/0.0.0.0:7447"]
    ports: ["127.0.0.1:7447:7447"]

  ik-service:
    image: ik-service
    depends_on: [router]
    command: ["--mode", "client", "--connect", "tcp/router:7447", "--workers", "2"]
    # lets the session tick threads use SCHED_FIFO (they fall back to the normal policy without)
    cap_add: [SYS_NICE]

  sample-client:
    image: ik-service
    depends_on: [ik-service]
    entrypoint: ["python", "/app/examples/solve_with_client.py"]
    command: ["--connect", "tcp/router:7447"]
    restart: on-failure
