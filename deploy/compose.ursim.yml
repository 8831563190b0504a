# URSim (Universal Robots' e-Series simulator) for the `ursim` profile. Kept apart from
# deploy/compose.yml: URSim is a 900 MB, amd64-only image that most users never pull.
#
#   docker compose -f deploy/compose.yml -f deploy/compose.ursim.yml --profile ursim up -d --wait
#   (or: telepick deploy up --profile ursim)
#
# The robot-ursim service (deploy/compose.yml) runs the robot service's `ur` driver with
# deploy/config/robot-ursim.yml, whose `ur.host: ursim` is this container's name on the bus
# network. PolyScope's web VNC is published on 127.0.0.1:6080 (http://127.0.0.1:6080/vnc.html).
# See deploy/URSIM.md.

services:
  ursim:
    profiles: [ursim]
    image: universalrobots/ursim_e-series:${URSIM_TAG:-5.12.6}
    platform: linux/amd64
    environment:
      ROBOT_MODEL: ${URSIM_ROBOT_MODEL:-UR5}
    networks: [bus]
    ports:
      - "127.0.0.1:6080:6080"      # PolyScope in a browser (noVNC)
      - "127.0.0.1:29999:29999"    # dashboard, for telepick's tools on the host
      - "127.0.0.1:30004:30004"    # RTDE, idem
    volumes:
      - ursim-programs:/ursim/programs
      - ursim-urcaps:/urcaps:ro    # drop the Robotiq URCap .jar here for the gripper socket (63352)
    healthcheck:
      # The dashboard server answers once PolyScope is up (that takes a minute).
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/29999 && head -c 10 <&3 | grep -q Connected"]
      interval: 10s
      timeout: 5s
      retries: 30
      start_period: 60s
    restart: unless-stopped

  robot-ursim:
    depends_on:
      ursim:
        condition: service_healthy

volumes:
  ursim-programs: {}
  ursim-urcaps: {}
