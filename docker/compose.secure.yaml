# The secure profile (SECURITY.md): a zenoh router with mutual TLS and an access control list
# (docker/secure/router.json5), the IK service behind it, and a sample operator client. Make the
# CA, certificates and configs on the host first (keys never enter the image):
#
#   python docker/secure/make_certs.py --out docker/secure/certs --cert-dir /etc/ik-secure \
#       --listen tls/0.0.0.0:7447 --connect tls/router:7447 --san router
#   sudo chown -R 10001 docker/secure/certs   # the image runs as uid 10001; keys stay mode 0600
#   docker compose -f docker/compose.secure.yaml up --build
#
# Clients on the host use configs rendered for the host from the same certificates:
#
#   python docker/secure/make_certs.py --out docker/secure/certs --config-out secure/host \
#       --connect tls/127.0.0.1:7447
#   ik --config secure/host/operator.json5 solve panda --pos 0.4 0.1 0.5 --quat 1 0 0 0
#
# Only the router is published (on the host's loopback; widen it to reach it from elsewhere: every
# link needs a certificate of this CA). The service listens nowhere and reaches the router only.
x-secure: &secure
  image: ik-service
  volumes: ["./secure/certs:/etc/ik-secure:ro"]

services:
  router:
    <<: *secure
    build: {context: .., dockerfile: docker/Dockerfile}
    entrypoint: ["python", "-m", "ik_client.router"]
    command: ["--config", "/etc/ik-secure/router.json5"]
    ports: ["127.0.0.1:7447:7447"]
    # refused TLS handshakes with their cause in the log (add
    # ",zenoh::net::routing::interceptor=trace" for every message the ACL denies)
    environment: ["RUST_LOG=warn"]

  ik-service:
    <<: *secure
    depends_on: [router]
    command: ["--config", "/etc/ik-secure/service.json5", "--workers", "2"]
    cap_add: [SYS_NICE]
    # a zenoh client gives up at start when the router is not up yet (or refuses its certificate)
    restart: on-failure

  sample-client:
    <<: *secure
    depends_on: [ik-service]
    entrypoint: ["ik"]
    command: ["--config", "/etc/ik-secure/operator.json5", "solve", "panda",
              "--pos", "0.4", "0.1", "0.5", "--quat", "1", "0", "0", "0"]
    restart: on-failure
