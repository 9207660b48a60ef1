# Malformed on purpose: broken YAML
cell: x
agents: [unclosed
