# A demo factory: four cells of three kinds on a mesh of three routers on this host.
# paper_cell and line_b are two lines of the paper's cell, so a finished_part order has two
# bidders; three_stage makes gearboxes and heavy_line pumps. Each cell lists the routers it
# may use, in order of preference: a client fails over to the next when one goes down.
# `shopfloor factory run domains/factory --sim-agents` brings it all up (docs/factory.md).
factory: demo_factory
description: Two paper-cell lines, a gearbox cell and a pump cell in three halls.

routers:
  hall_a: {listen: tcp/127.0.0.1:7451}
  hall_b: {listen: tcp/127.0.0.1:7452, connect: [hall_a]}
  hall_c: {listen: tcp/127.0.0.1:7453, connect: [hall_a, hall_b]}

cells:
  paper_cell: {dir: ../paper_cell, routers: [hall_a, hall_c]}
  line_b: {dir: ../paper_cell, routers: [hall_b, hall_c]}
  three_stage: {dir: ../three_stage, routers: [hall_b, hall_a]}
  heavy_line: {dir: ../heavy_line, routers: [hall_c, hall_a]}

coordinator: {routers: [hall_a, hall_b, hall_c]}

products:
  finished_part: {}     # delivered where each cell's own goal puts it (storage_3)
  gearbox: {}
  pump: {}

routing:
  choose: cost          # the least marginal cost wins; the sooner completion breaks ties
  quote_timeout: 2.0
