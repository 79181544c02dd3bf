# UMEDA on Flower's deployment runtime with TLS and SuperNode authentication (the
# secure variant of compose.yml). Make the files first, from the repository root:
#
#   umeda deploy certs docker/certs --host superlink --host <public name of this host> \
#       --supernodes 2
#   sudo chown -R 49999:49999 docker/certs    # the Flower images run as user app (49999)
#   docker compose -f docker/compose.tls.yml up --build -d superlink superexec-serverapp
#   umeda deploy register docker/certs/keys/supernode-*.pub --connection umeda-docker-tls
#   docker compose -f docker/compose.tls.yml up -d
#
# (the connection umeda-docker-tls: see README.md in this folder). The SuperLink refuses
# every SuperNode whose public key is not registered; such a node exits and is restarted.
# Registrations live in the SuperLink's in-memory state: after a SuperLink restart
# register the keys again (or add --database with a volume owned by uid 49999). Port 8000
# is published on every interface, so SuperNodes on other machines (docker/edge.yml) can
# join.
name: umeda-tls

x-app: &app
  image: umeda-superexec:0.1.0
  build:
    context: ..
    dockerfile: docker/Dockerfile
  environment:
    FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION: "1"
  restart: on-failure:5

x-supernode: &supernode
  image: flwr/supernode:1.42.0
  restart: unless-stopped
  depends_on:
    - superlink

services:
  superlink:
    image: flwr/superlink:1.42.0
    command:
      - --ssl-ca-certfile
      - /app/certs/ca.crt
      - --ssl-certfile
      - /app/certs/server.pem
      - --ssl-keyfile
      - /app/certs/server.key
      - --enable-supernode-auth
      - --isolation
      - process
      - --disable-runtime-dependency-installation
      - --host
      - 0.0.0.0
      - --port
      - "8000"
    environment:
      FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION: "1"
    volumes:
      - ./certs/ca.crt:/app/certs/ca.crt:ro
      - ./certs/server.pem:/app/certs/server.pem:ro
      - ./certs/server.key:/app/certs/server.key:ro
    ports:
      - 8000:8000

  superexec-serverapp:
    <<: *app
    command:
      # The SuperLink's Runtime API is on its TLS port; "superlink" is in the certificate.
      - --root-certificates
      - /app/certs/ca.crt
      - --runtime-api-address
      - superlink:8000
    volumes:
      - ./certs/ca.crt:/app/certs/ca.crt:ro
    depends_on:
      - superlink

  supernode-0:
    <<: *supernode
    command:
      - --superlink
      - superlink:8000
      - --root-certificates
      - /app/certs/ca.crt
      - --auth-supernode-private-key
      - /app/keys/supernode.key
      - --isolation
      - process
      - --host
      - 0.0.0.0
      - --port
      - "9094"
      - --node-config
      - partition-id=0 num-partitions=2
    volumes:
      - ./certs/ca.crt:/app/certs/ca.crt:ro
      - ./certs/keys/supernode-0.key:/app/keys/supernode.key:ro

  superexec-clientapp-0:
    <<: *app
    command:
      # The SuperNode's Runtime API stays on the compose network (not published).
      - --insecure
      - --runtime-api-address
      - supernode-0:9094
    depends_on:
      - supernode-0

  supernode-1:
    <<: *supernode
    command:
      - --superlink
      - superlink:8000
      - --root-certificates
      - /app/certs/ca.crt
      - --auth-supernode-private-key
      - /app/keys/supernode.key
      - --isolation
      - process
      - --host
      - 0.0.0.0
      - --port
      - "9094"
      - --node-config
      - partition-id=1 num-partitions=2
    volumes:
      - ./certs/ca.crt:/app/certs/ca.crt:ro
      - ./certs/keys/supernode-1.key:/app/keys/supernode.key:ro

  superexec-clientapp-1:
    <<: *app
    command:
      - --insecure
      - --runtime-api-address
      - supernode-1:9094
    depends_on:
      - supernode-1
