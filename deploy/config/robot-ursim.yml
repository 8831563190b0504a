# The robot service against URSim (profile ursim): the ur driver. Add the ur driver's connection
# settings (URSim's address, the service name in deploy/compose.ursim.yml) here once the driver
# defines them; `telepick config robot --config deploy/config/robot-ursim.yml` shows the result.
driver: ur
