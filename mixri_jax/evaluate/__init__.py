"""Evaluation on BOP (SPEC 4, 7, 10): detections -> references -> crops -> batched network -> PnP -> BOP19 CSV."""
