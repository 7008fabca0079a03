# kiln on Debian with Mesa's software Vulkan, for machines without a GPU.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends mesa-vulkan-drivers ca-certificates \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/kiln /usr/local/bin/kiln
EXPOSE 7878
ENTRYPOINT ["kiln"]
# Inside a container loopback is not reachable from the host: listen on all interfaces.
CMD ["serve", "--demo", "cornell", "--texel-density", "24", "--listen", "0.0.0.0:7878"]
