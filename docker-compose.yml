# AntiGrounding in docker compose: a Zenoh router and the seven services, each in its own container.
#
#   export AG_TOKEN_SECRET=$(python -c 'import secrets; print(secrets.token_urlsafe(32))')
#   export AG_API_TOKEN=$(python -c 'import secrets; print(secrets.token_urlsafe(24))')
#   docker compose up --build
#   curl localhost:8080/health
#   curl -X POST localhost:8080/episodes -H 'content-type: application/json' -d '{"task": "sponge_stacking", "seed": 0}'
#
# Every service runs `python -m services.<name> --config /app/configs/compose.toml`; ./configs is mounted
# read-only, so a config change needs only a restart, not a rebuild. The services are Zenoh peers: they dial
# the router (tcp/zenoh:7447, retrying in the background until it is up) and then mesh with each other.
# Scale the render farm with `docker compose up --scale render=N` (each replica names itself host-pid).
# tests/test_compose.py starts the services of this file as local processes (there is no Docker engine in CI);
# like `docker compose up`, it leaves out services of profiles (secure, ursim).
#
# The `secure` profile is the same system over mutual TLS with an access-control policy (README.md, "The secure
# profile"): a router that accepts only TLS links from certificates of the deployment's CA, services that are Zenoh
# clients of it and listen nowhere, and a default-deny policy keyed on each certificate's common name.
#
#   deploy/make-certs.sh                                   CA + one identity per service into deploy/certs/
#   AG_TOKEN_SECRET=... docker compose --profile secure up --build control-secure
#   curl localhost:8081/health
#
# Naming control-secure starts it and, through depends_on, the rest of the profile, not the default services. The
# profile's services live on their own network (`secure`), where the router answers as `zenoh`; its API is
# published on 8081 so that it never collides with the default stack.

name: antigrounding

x-env: &env
  PYTHONUNBUFFERED: "1"
  # The base Zenoh config of every service: peer mode, dial the router until it answers (deploy/zenoh/peer.json5).
  ZENOH_CONFIG: /app/deploy/zenoh/peer.json5

x-service: &service
  build:
    context: .
    dockerfile: deploy/Dockerfile
  image: antigrounding:latest
  init: true
  restart: unless-stopped
  stop_grace_period: 15s
  environment: *env
  volumes:
    - ./configs:/app/configs:ro
  depends_on:
    - zenoh

# The services of the secure profile: the same image and commands with compose-secure.toml, the secure base Zenoh
# config, and the service's own certificate directory (deploy/make-certs.sh) mounted read-only on /certs. A
# container sees only its own key; the CA key is never mounted.
x-secure-env: &secure-env
  PYTHONUNBUFFERED: "1"
  # Zenoh client of the secure router over mutual TLS, listening nowhere (deploy/zenoh/secure/client.json5).
  ZENOH_CONFIG: /app/deploy/zenoh/secure/client.json5

x-secure-service: &secure-service
  <<: *service
  profiles: ["secure"]
  environment: *secure-env
  networks:
    - secure
  depends_on:
    - zenoh-secure

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    init: true
    restart: unless-stopped
    command: ["-c", "/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/router.json5:ro
    ports:
      - "7447:7447"

  twin:
    <<: *service
    command: ["python", "-m", "services.twin", "--config", "/app/configs/compose.toml"]
    environment:
      <<: *env
      # Only the twin (signs validated segments) and the executor (verifies them) hold the secret.
      AG_TOKEN_SECRET: ${AG_TOKEN_SECRET:?set AG_TOKEN_SECRET (16+ characters) for the twin and the executor}

  executor:
    <<: *service
    command: ["python", "-m", "services.executor", "--config", "/app/configs/compose.toml"]
    # The RTDE driver's 125 Hz loop runs SCHED_FIFO (services/executor/README.md): the unprivileged user may, up to
    # this priority. Without it the driver falls back to normal scheduling and says so in its health.
    ulimits:
      rtprio: 90
    environment:
      <<: *env
      AG_TOKEN_SECRET: ${AG_TOKEN_SECRET:?set AG_TOKEN_SECRET (16+ characters) for the twin and the executor}

  render:
    <<: *service
    command: ["python", "-m", "services.render", "--config", "/app/configs/compose.toml"]
    deploy:
      replicas: 2

  evaluator-oracle:
    <<: *service
    # One worker per configured evaluator: --instance is the evaluator's name in the config's [[evaluators]].
    command: ["python", "-m", "services.evaluator", "--config", "/app/configs/compose.toml", "--instance", "oracle"]
    environment:
      <<: *env
      # Keys of VLM providers, for evaluators configured with one (the oracle needs none).
      OPENAI_API_KEY: ${OPENAI_API_KEY:-}
      ANTHROPIC_API_KEY: ${ANTHROPIC_API_KEY:-}
      GEMINI_API_KEY: ${GEMINI_API_KEY:-}
    deploy:
      replicas: 1

  fusion:
    <<: *service
    command: ["python", "-m", "services.fusion", "--config", "/app/configs/compose.toml"]

  perception-sim:
    <<: *service
    # One per [[perception]] entry: --instance is the entry's name (services/perception/README.md). An aruco source
    # on a USB camera also needs the device: `devices: ["/dev/video0:/dev/video0"]`.
    command: ["python", "-m", "services.perception", "--config", "/app/configs/compose.toml", "--instance", "sim"]

  control:
    <<: *service
    command: ["python", "-m", "services.control", "--config", "/app/configs/compose.toml"]
    environment:
      <<: *env
      # compose.toml enables the rtde backend: the endpoints that start or stop motion then require this token.
      AG_API_TOKEN: ${AG_API_TOKEN:?set AG_API_TOKEN, the REST bearer token for POST /episodes and abort (16+ characters)}
    ports:
      - "8080:8080"
    volumes:
      - ./configs:/app/configs:ro
      - control-store:/app/var
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import httpx, sys; sys.exit(0 if httpx.get('http://127.0.0.1:8080/health', timeout=5).json()['ok'] else 1)"
      interval: 10s
      timeout: 8s
      start_period: 30s
      retries: 3

  # ------------------------------------------------------------------------------------ profile: secure
  zenoh-secure:
    image: eclipse/zenoh:1.10.2
    profiles: ["secure"]
    init: true
    restart: unless-stopped
    # No REST plugin (zenohd's help calls it on by default, port 8000; `none` rules it out): it would reach the
    # router's own session, which the access-control policy does not cover.
    command: ["-c", "/router-secure.json5", "--rest-http-port", "none"]
    volumes:
      - ./deploy/zenoh/router-secure.json5:/router-secure.json5:ro
      - ${AG_CERTS_DIR:-./deploy/certs}/zenoh-router:/certs:ro
    networks:
      secure:
        # The name the services dial (tls/zenoh:7448) and one of the SANs of the router's certificate.
        aliases:
          - zenoh
    ports:
      # For services on other hosts (docs/deployment.md, "Deployment across hosts").
      - "7448:7448"

  twin-secure:
    <<: *secure-service
    command: ["python", "-m", "services.twin", "--config", "/app/configs/compose-secure.toml"]
    environment:
      <<: *secure-env
      AG_TOKEN_SECRET: ${AG_TOKEN_SECRET:?set AG_TOKEN_SECRET (16+ characters) for the twin and the executor}
    volumes:
      - ./configs:/app/configs:ro
      - ${AG_CERTS_DIR:-./deploy/certs}/twin:/certs:ro

  executor-secure:
    <<: *secure-service
    command: ["python", "-m", "services.executor", "--config", "/app/configs/compose-secure.toml"]
    ulimits:
      rtprio: 90
    environment:
      <<: *secure-env
      AG_TOKEN_SECRET: ${AG_TOKEN_SECRET:?set AG_TOKEN_SECRET (16+ characters) for the twin and the executor}
    volumes:
      - ./configs:/app/configs:ro
      - ${AG_CERTS_DIR:-./deploy/certs}/executor:/certs:ro

  render-secure:
    <<: *secure-service
    command: ["python", "-m", "services.render", "--config", "/app/configs/compose-secure.toml"]
    # Every replica holds the render identity: the policy grants per service, not per worker.
    volumes:
      - ./configs:/app/configs:ro
      - ${AG_CERTS_DIR:-./deploy/certs}/render:/certs:ro
    deploy:
      replicas: 2

  evaluator-oracle-secure:
    <<: *secure-service
    command:
      ["python", "-m", "services.evaluator", "--config", "/app/configs/compose-secure.toml", "--instance", "oracle"]
    environment:
      <<: *secure-env
      OPENAI_API_KEY: ${OPENAI_API_KEY:-}
      ANTHROPIC_API_KEY: ${ANTHROPIC_API_KEY:-}
      GEMINI_API_KEY: ${GEMINI_API_KEY:-}
    volumes:
      - ./configs:/app/configs:ro
      - ${AG_CERTS_DIR:-./deploy/certs}/evaluator:/certs:ro
    deploy:
      replicas: 1

  fusion-secure:
    <<: *secure-service
    command: ["python", "-m", "services.fusion", "--config", "/app/configs/compose-secure.toml"]
    volumes:
      - ./configs:/app/configs:ro
      - ${AG_CERTS_DIR:-./deploy/certs}/fusion:/certs:ro

  perception-sim-secure:
    <<: *secure-service
    command:
      ["python", "-m", "services.perception", "--config", "/app/configs/compose-secure.toml", "--instance", "sim"]
    volumes:
      - ./configs:/app/configs:ro
      - ${AG_CERTS_DIR:-./deploy/certs}/perception:/certs:ro

  control-secure:
    <<: *secure-service
    command: ["python", "-m", "services.control", "--config", "/app/configs/compose-secure.toml"]
    environment:
      <<: *secure-env
      AG_API_TOKEN: ${AG_API_TOKEN:?set AG_API_TOKEN, the REST bearer token for POST /episodes and abort (16+ characters)}
    ports:
      - "8081:8080"
    volumes:
      - ./configs:/app/configs:ro
      - ${AG_CERTS_DIR:-./deploy/certs}/control:/certs:ro
      - control-store-secure:/app/var
    # `docker compose --profile secure up control-secure` starts the whole profile through these.
    depends_on:
      - zenoh-secure
      - twin-secure
      - executor-secure
      - render-secure
      - evaluator-oracle-secure
      - fusion-secure
      - perception-sim-secure
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import httpx, sys; sys.exit(0 if httpx.get('http://127.0.0.1:8080/health', timeout=5).json()['ok'] else 1)"
      interval: 10s
      timeout: 8s
      start_period: 30s
      retries: 3

  # Opt-in: `docker compose --profile ursim up` adds Universal Robots' URSim, a simulated UR5e controller with
  # PolyScope in the browser (http://localhost:6080/vnc.html). Episodes that ask for the "rtde" backend drive it:
  # the executor reaches it as host "ursim" (configs/compose.toml, [executor.rtde]). docs/deployment.md: "A simulated UR5e".
  ursim:
    image: universalrobots/ursim_e-series:5.21.0
    profiles: ["ursim"]
    init: true
    environment:
      ROBOT_MODEL: UR5  # in the e-series image: the UR5e
    ports:
      # Loopback only: the controller's interfaces have no authentication.
      - "127.0.0.1:6080:6080"  # PolyScope (noVNC)
      - "127.0.0.1:29999:29999"  # dashboard server (power on, brake release, unlock protective stop)
    volumes:
      - ursim-programs:/ursim/programs

volumes:
  control-store:
  control-store-secure:
  ursim-programs:

networks:
  secure:
