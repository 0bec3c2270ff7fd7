"""Fine-tuning the pre-trained encoders: BEV decoder (SECOND + FPN), detection (TransFusion) and its evaluation."""
