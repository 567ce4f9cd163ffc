"""VDA 5050 AMR bridge: vehicles' drops at the cell's station -> acknowledged deliveries (docs/vda5050.md)."""
