# The robot service against URSim (profile ursim): the ur driver, talking to the `ursim`
# container of deploy/compose.ursim.yml. `telepick config robot --config deploy/config/robot-ursim.yml`
# shows the result. Without Docker, `telepick emulate-ur` plays the same controller on 127.0.0.1.
driver: ur
ur:
  host: ursim
  # URSim starts in local mode; the dashboard cannot switch it to remote control, so let the
  # driver connect anyway (a real robot keeps the check: see deploy/URSIM.md).
  remote_control_check: false
