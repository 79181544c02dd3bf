# One SuperNode on an edge box, joining a SuperLink on another machine over TLS with
# SuperNode authentication. Copy to the box: this file, the app image (build it there
# with docker/Dockerfile, or `docker save` / `docker load` it), the CA certificate and
# this node's private key:
#
#   edge/ca.crt              <- docker/certs/ca.crt            (public)
#   edge/supernode.key       <- docker/certs/keys/supernode-<i>.key   (this node only)
#
#   SUPERLINK=link.example.lan:8000 PARTITION_ID=3 NUM_PARTITIONS=10 \
#       docker compose -f edge.yml up -d
#
# The box needs outbound TCP to the SuperLink's port only (8000 by default); nothing on
# the box is published. The SuperLink's certificate must name the host in SUPERLINK
# (umeda deploy certs ... --host <that name>), and supernode-<i>.pub must be registered
# with the SuperLink (umeda deploy register) before the node can join.
name: umeda-edge

services:
  supernode:
    image: flwr/supernode:1.42.0
    command:
      - --superlink
      - ${SUPERLINK:?set SUPERLINK=host:port of the SuperLink}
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
      - partition-id=${PARTITION_ID:?set PARTITION_ID} num-partitions=${NUM_PARTITIONS:?set NUM_PARTITIONS}
    volumes:
      - ${EDGE_DIR:-./edge}/ca.crt:/app/certs/ca.crt:ro
      - ${EDGE_DIR:-./edge}/supernode.key:/app/keys/supernode.key:ro
    restart: unless-stopped

  superexec-clientapp:
    image: umeda-superexec:0.1.0
    command:
      - --insecure
      - --runtime-api-address
      - supernode:9094
    environment:
      FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION: "1"
    depends_on:
      - supernode
    restart: unless-stopped
