from kinematics.cli import main

main()
