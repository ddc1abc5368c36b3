from csa_lightning.cli import main

main()
