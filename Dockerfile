# kiln on Debian with Mesa's software Vulkan, for machines without a GPU.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends mesa-vulkan-drivers ca-certificates \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/kiln /usr/local/bin/kiln
ENTRYPOINT ["kiln"]
CMD ["inspect", "--demo", "cornell"]
