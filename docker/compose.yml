# UMEDA on Flower's deployment runtime, all on one Docker host, without TLS (try-out only:
# the SuperLink's HTTP API is published on 127.0.0.1 and nothing is encrypted). For TLS
# and SuperNode authentication use compose.tls.yml; for SuperNodes on other machines see
# README.md in this folder.
#
#   docker compose -f docker/compose.yml up --build -d
#   flwr run . umeda-docker --stream          # connection: see README.md
#
# Per node: a SuperNode (Flower's image) and a SuperExec with the app (docker/Dockerfile)
# that runs its ClientApp; SuperNode i serves partition i of 2 (--node-config). The
# SuperLink's SuperExec runs the ServerApp. Process isolation: the SuperExecs reach the
# Runtime APIs on the compose network.
name: umeda

x-app: &app
  image: umeda-superexec:0.1.0
  build:
    context: ..
    dockerfile: docker/Dockerfile
  environment:
    FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION: "1"
  restart: on-failure:5

services:
  superlink:
    image: flwr/superlink:1.42.0
    command:
      - --insecure
      - --isolation
      - process
      - --disable-runtime-dependency-installation
      - --host
      - 0.0.0.0
      - --port
      - "8000"
    environment:
      FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION: "1"
    ports:
      - 127.0.0.1:8000:8000

  superexec-serverapp:
    <<: *app
    command:
      - --insecure
      - --runtime-api-address
      - superlink:8000
    depends_on:
      - superlink

  supernode-0:
    image: flwr/supernode:1.42.0
    command:
      - --insecure
      - --superlink
      - superlink:8000
      - --isolation
      - process
      - --host
      - 0.0.0.0
      - --port
      - "9094"
      - --node-config
      - partition-id=0 num-partitions=2
    depends_on:
      - superlink

  superexec-clientapp-0:
    <<: *app
    command:
      - --insecure
      - --runtime-api-address
      - supernode-0:9094
    depends_on:
      - supernode-0

  supernode-1:
    image: flwr/supernode:1.42.0
    command:
      - --insecure
      - --superlink
      - superlink:8000
      - --isolation
      - process
      - --host
      - 0.0.0.0
      - --port
      - "9094"
      - --node-config
      - partition-id=1 num-partitions=2
    depends_on:
      - superlink

  superexec-clientapp-1:
    <<: *app
    command:
      - --insecure
      - --runtime-api-address
      - supernode-1:9094
    depends_on:
      - supernode-1
