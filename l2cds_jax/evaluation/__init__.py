"""What is measured on a trained run: MSNN with its floors (evaluate), the analyses beyond it
(analysis), and the wedges' score against their true mirror map (mirror)."""
