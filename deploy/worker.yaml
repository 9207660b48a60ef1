# The paper cell's worker as an agent process of its own:
#   shopfloor console --config deploy/worker.yaml                       (the text console)
#   shopfloor screen --config deploy/worker.yaml --http 127.0.0.1:8090  (the worker screen)
# `cell` is the cell's name (the `name:` of domains/paper_cell/cell.yaml), not its path;
# `agent` is the worker's name in that cell. The bus path is relative to this file: the
# router's clients, so start `shopfloor router` first and give the daemon the same --bus.
cell: paper_cell
agent: worker
heartbeat_period: 0.5
bus: zenoh/client.json5
