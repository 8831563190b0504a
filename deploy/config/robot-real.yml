# The robot service in the real cell (profile real): the ur driver against the UR5e controller.
# Point TELEPICK_ROBOT_CONFIG at the site's own file (robot address, limits) instead of editing this.
driver: ur
