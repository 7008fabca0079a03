# A sharded bake: NATS with JetStream, one front server and four workers for three shards
# (the fourth stands by and takes over a dead worker's shard). See docs/deploy.md.
#   docker build -t kiln .            # from the repository root
#   docker compose -f docs/deploy/compose.yml up
services:
  nats:
    image: nats:2.10
    command: ["-js", "-sd", "/data", "-m", "8222"]
    volumes: ["nats-data:/data"]
    ports: ["4222:4222", "8222:8222"]

  front:
    image: kiln
    depends_on: [nats]
    restart: unless-stopped
    command: ["serve", "--demo", "warehouse", "--size", "8", "--texel-density", "8",
              "--nats", "nats://nats:4222", "--nats-log", "warehouse", "--shards", "3",
              "--token-file", "/run/secrets/kiln_token", "--listen", "0.0.0.0:7878"]
    secrets: [kiln_token]
    ports: ["7878:7878"]

  worker:
    image: kiln
    depends_on: [nats, front]
    restart: unless-stopped
    command: ["worker", "--nats", "nats://nats:4222", "--nats-log", "warehouse",
              "--shards", "3", "--lease-seconds", "10", "--listen", "0.0.0.0:9100"]
    deploy:
      replicas: 4

secrets:
  kiln_token:
    file: ./kiln_token.txt

volumes:
  nats-data:
