# telepick in containers: the eclipse/zenoh router and one container per service, on the closed
# bus (TLS, client certificates, access control by certificate name; see deploy/README.md).
#
#   telepick certs ~/.local/share/telepick/certs --group-readable     # once
#   TELEPICK_CERTS=~/.local/share/telepick/certs docker compose -f deploy/compose.yml up -d
#   (or simply: telepick deploy up  [--profile sim|ursim|real])
#
# Profiles (deploy/.env makes sim the default):
#   sim    the digital twin: robot's sim driver, capture rendering the twin
#   ursim  robot's ur driver against URSim (add -f deploy/compose.ursim.yml), capture on the twin
#   real   the cell: robot's ur driver against the UR5e, capture from the RealSense
# Services without a profile (router, fusion, detector, objectdb, planner, ui) run in all three.
# Two hosts: start a subset on each and connect the routers (deploy/README.md, "Two hosts").

name: telepick

x-service: &service
  init: true
  restart: unless-stopped
  user: "10001:10001"
  # The group that may read the private keys on the host (telepick deploy sets it).
  group_add: ["${TELEPICK_CERTS_GID:-10001}"]
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  networks: [bus]
  depends_on:
    router:
      condition: service_healthy
  healthcheck:
    test: ["CMD", "telepick", "-q", "health"]
    interval: 10s
    timeout: 8s
    retries: 3
    start_period: 60s

x-bus: &bus
  TELEPICK_CONNECT: tls/router:7447
  TELEPICK_TLS_CA: /run/secrets/ca.pem

services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    user: "10001:10001"
    group_add: ["${TELEPICK_CERTS_GID:-10001}"]
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    networks: [bus]
    # connect/endpoints: the other host's router in the two-host layout, else none.
    command: ["-c", "/etc/zenoh/router.json5", "--cfg", "connect/endpoints:${TELEPICK_ROUTER_CONNECT:-[]}"]
    environment:
      RUST_LOG: ${TELEPICK_ROUTER_LOG:-info}
    ports:
      - "${TELEPICK_ROUTER_PUBLISH:-127.0.0.1:7447}:7447"
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    secrets:
      - {source: ca, target: ca.pem}
      - {source: router-cert, target: router.pem}
      - {source: router-key, target: router.key}
    healthcheck:
      test: ["CMD-SHELL", "nc -z 127.0.0.1 7447"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 5s

  # -- robot host: the arm and the camera on it ---------------------------------------------------
  robot:
    <<: *service
    profiles: [sim]
    image: telepick-robot:${TELEPICK_VERSION:-0.1.0}
    build: {context: .., dockerfile: deploy/Dockerfile, args: {SERVICE: robot}}
    command: ["run", "robot"]
    environment:
      <<: *bus
      TELEPICK_SERVICE: robot
      TELEPICK_TLS_CERT: /run/secrets/robot.pem
      TELEPICK_TLS_KEY: /run/secrets/robot.key
      TELEPICK_ROBOT_BUS__CELL: ${TELEPICK_CELL:-c1}
      TELEPICK_ROBOT_DRIVER: sim
    secrets: &robot-secrets
      - {source: ca, target: ca.pem}
      - {source: robot-cert, target: robot.pem}
      - {source: robot-key, target: robot.key}

  robot-ursim:
    <<: *service
    profiles: [ursim]
    image: telepick-robot:${TELEPICK_VERSION:-0.1.0}
    build: {context: .., dockerfile: deploy/Dockerfile, args: {SERVICE: robot}}
    command: ["run", "robot", "--config", "/etc/telepick/robot.yml"]
    environment:
      <<: *bus
      TELEPICK_SERVICE: robot
      TELEPICK_TLS_CERT: /run/secrets/robot.pem
      TELEPICK_TLS_KEY: /run/secrets/robot.key
      TELEPICK_ROBOT_BUS__CELL: ${TELEPICK_CELL:-c1}
    volumes:
      - ${TELEPICK_ROBOT_CONFIG:-./config/robot-ursim.yml}:/etc/telepick/robot.yml:ro
    secrets: *robot-secrets

  robot-real:
    <<: *service
    profiles: [real]
    image: telepick-robot:${TELEPICK_VERSION:-0.1.0}
    build: {context: .., dockerfile: deploy/Dockerfile, args: {SERVICE: robot}}
    command: ["run", "robot", "--config", "/etc/telepick/robot.yml"]
    environment:
      <<: *bus
      TELEPICK_SERVICE: robot
      TELEPICK_TLS_CERT: /run/secrets/robot.pem
      TELEPICK_TLS_KEY: /run/secrets/robot.key
      TELEPICK_ROBOT_BUS__CELL: ${TELEPICK_CELL:-c1}
    volumes:
      - ${TELEPICK_ROBOT_CONFIG:-./config/robot-real.yml}:/etc/telepick/robot.yml:ro
    secrets: *robot-secrets

  capture:
    <<: *service
    profiles: [sim, ursim]
    image: telepick-capture:${TELEPICK_VERSION:-0.1.0}
    build: {context: .., dockerfile: deploy/Dockerfile, args: {SERVICE: capture}}
    command: ["run", "capture"]
    environment: &capture-env
      <<: *bus
      TELEPICK_SERVICE: capture
      TELEPICK_TLS_CERT: /run/secrets/capture.pem
      TELEPICK_TLS_KEY: /run/secrets/capture.key
      TELEPICK_CAPTURE_BUS__CELL: ${TELEPICK_CELL:-c1}
      TELEPICK_CAPTURE_SOURCE: sim
    volumes: &recordings
      - recordings:/var/lib/telepick/recordings
    secrets: &capture-secrets
      - {source: ca, target: ca.pem}
      - {source: capture-cert, target: capture.pem}
      - {source: capture-key, target: capture.key}

  capture-real:
    <<: *service
    profiles: [real]
    image: telepick-capture:${TELEPICK_VERSION:-0.1.0}
    build: {context: .., dockerfile: deploy/Dockerfile, args: {SERVICE: capture}}
    command: ["run", "capture"]
    environment:
      <<: *capture-env
      TELEPICK_CAPTURE_SOURCE: realsense
    devices:
      - /dev/bus/usb:/dev/bus/usb
    volumes: *recordings
    secrets: *capture-secrets

  # -- perception host: away from the radiation --------------------------------------------------
  fusion:
    <<: *service
    image: telepick-fusion:${TELEPICK_VERSION:-0.1.0}
    build: {context: .., dockerfile: deploy/Dockerfile, args: {SERVICE: fusion}}
    command: ["run", "fusion"]
    environment:
      <<: *bus
      TELEPICK_SERVICE: fusion
      TELEPICK_TLS_CERT: /run/secrets/fusion.pem
      TELEPICK_TLS_KEY: /run/secrets/fusion.key
      TELEPICK_FUSION_BUS__CELL: ${TELEPICK_CELL:-c1}
    secrets:
      - {source: ca, target: ca.pem}
      - {source: fusion-cert, target: fusion.pem}
      - {source: fusion-key, target: fusion.key}

  detector:
    <<: *service
    image: telepick-detector:${TELEPICK_VERSION:-0.1.0}
    build: {context: .., dockerfile: deploy/Dockerfile, args: {SERVICE: detector}}
    command: ["run", "detector"]
    environment:
      <<: *bus
      TELEPICK_SERVICE: detector
      TELEPICK_TLS_CERT: /run/secrets/detector.pem
      TELEPICK_TLS_KEY: /run/secrets/detector.key
      TELEPICK_DETECTOR_BUS__CELL: ${TELEPICK_CELL:-c1}
    secrets:
      - {source: ca, target: ca.pem}
      - {source: detector-cert, target: detector.pem}
      - {source: detector-key, target: detector.key}

  objectdb:
    <<: *service
    image: telepick-objectdb:${TELEPICK_VERSION:-0.1.0}
    build: {context: .., dockerfile: deploy/Dockerfile, args: {SERVICE: objectdb}}
    command: ["run", "objectdb"]
    environment:
      <<: *bus
      TELEPICK_SERVICE: objectdb
      TELEPICK_TLS_CERT: /run/secrets/objectdb.pem
      TELEPICK_TLS_KEY: /run/secrets/objectdb.key
      TELEPICK_OBJECTDB_BUS__CELL: ${TELEPICK_CELL:-c1}
      TELEPICK_OBJECTDB_DATABASE_PATH: /var/lib/telepick/objects/objects.sqlite
    volumes:
      - objects:/var/lib/telepick/objects
    secrets:
      - {source: ca, target: ca.pem}
      - {source: objectdb-cert, target: objectdb.pem}
      - {source: objectdb-key, target: objectdb.key}

  planner:
    <<: *service
    image: telepick-planner:${TELEPICK_VERSION:-0.1.0}
    build: {context: .., dockerfile: deploy/Dockerfile, args: {SERVICE: planner}}
    command: ["run", "planner"]
    environment:
      <<: *bus
      TELEPICK_SERVICE: planner
      TELEPICK_TLS_CERT: /run/secrets/planner.pem
      TELEPICK_TLS_KEY: /run/secrets/planner.key
      TELEPICK_PLANNER_BUS__CELL: ${TELEPICK_CELL:-c1}
    depends_on:
      router: {condition: service_healthy}
      objectdb: {condition: service_healthy}
    secrets:
      - {source: ca, target: ca.pem}
      - {source: planner-cert, target: planner.pem}
      - {source: planner-key, target: planner.key}

  ui:
    <<: *service
    image: telepick-ui:${TELEPICK_VERSION:-0.1.0}
    build: {context: .., dockerfile: deploy/Dockerfile, args: {SERVICE: ui}}
    command: ["run", "ui"]
    environment:
      <<: *bus
      TELEPICK_SERVICE: ui
      TELEPICK_TLS_CERT: /run/secrets/ui.pem
      TELEPICK_TLS_KEY: /run/secrets/ui.key
      TELEPICK_UI_BUS__CELL: ${TELEPICK_CELL:-c1}
    ports:
      - "${TELEPICK_UI_PUBLISH:-127.0.0.1:8080}:8080"
    volumes: *recordings
    depends_on:
      router: {condition: service_healthy}
      planner: {condition: service_healthy}
      objectdb: {condition: service_healthy}
    secrets:
      - {source: ca, target: ca.pem}
      - {source: ui-cert, target: ui.pem}
      - {source: ui-key, target: ui.key}

networks:
  bus: {}

volumes:
  objects: {}       # the object library (objectdb's SQLite)
  recordings: {}    # MCAP recordings (telepick record / replay)

# Certificates and keys come from the host at run time, never from the image or the repository.
secrets:
  ca: {file: "${TELEPICK_CERTS:?set TELEPICK_CERTS to a directory from telepick certs}/ca.pem"}
  router-cert: {file: "${TELEPICK_CERTS:?}/router.pem"}
  router-key: {file: "${TELEPICK_CERTS:?}/router.key"}
  capture-cert: {file: "${TELEPICK_CERTS:?}/capture.pem"}
  capture-key: {file: "${TELEPICK_CERTS:?}/capture.key"}
  fusion-cert: {file: "${TELEPICK_CERTS:?}/fusion.pem"}
  fusion-key: {file: "${TELEPICK_CERTS:?}/fusion.key"}
  detector-cert: {file: "${TELEPICK_CERTS:?}/detector.pem"}
  detector-key: {file: "${TELEPICK_CERTS:?}/detector.key"}
  objectdb-cert: {file: "${TELEPICK_CERTS:?}/objectdb.pem"}
  objectdb-key: {file: "${TELEPICK_CERTS:?}/objectdb.key"}
  planner-cert: {file: "${TELEPICK_CERTS:?}/planner.pem"}
  planner-key: {file: "${TELEPICK_CERTS:?}/planner.key"}
  robot-cert: {file: "${TELEPICK_CERTS:?}/robot.pem"}
  robot-key: {file: "${TELEPICK_CERTS:?}/robot.key"}
  ui-cert: {file: "${TELEPICK_CERTS:?}/ui.pem"}
  ui-key: {file: "${TELEPICK_CERTS:?}/ui.key"}
